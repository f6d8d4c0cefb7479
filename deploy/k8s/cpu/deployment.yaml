# seeq-serve on CPUs: the demo critic, small critics, clusters without GPUs (SeeQ-3B in f32 runs, slowly, in
# ~12 GB). This is a complete Deployment, not a patch over a base one, so the variant renders by plain
# concatenation (deploy/README.md, "Why no patches"); deploy/validate.sh checks both variants' Deployments
# against the same invariants and the base resources.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: seeq
  namespace: seeq
  labels:
    app.kubernetes.io/name: seeq-serve
    app.kubernetes.io/component: critic
    app.kubernetes.io/part-of: seeq
spec:
  replicas: 2
  revisionHistoryLimit: 5
  # Startup (load + verify + warm-up of a 3B critic from the hub or the store) may take minutes.
  progressDeadlineSeconds: 900
  selector:
    matchLabels:
      app.kubernetes.io/name: seeq-serve
      app.kubernetes.io/component: critic
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must be ready before an old one goes: capacity never dips during a rollout.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: seeq-serve
        app.kubernetes.io/component: critic
        app.kubernetes.io/part-of: seeq
    spec:
      serviceAccountName: seeq
      automountServiceAccountToken: false
      # preStop sleep (10 s) + drain_timeout_s (30 s) + 5 s margin. The grace period counts from the moment
      # the pod is deleted and includes the preStop hook, so it must cover both, or the kubelet SIGKILLs the
      # server in the middle of its drain.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Makes the Secret files group-readable by the server, and the store writable where the volume
        # supports ownership changes (many NFS/EFS drivers do not: see deploy/README.md).
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      # Uncomment to keep the pods off GPU nodes (or onto a node pool of your choice):
      # nodeSelector:
      #   kubernetes.io/arch: amd64
      topologySpreadConstraints:
        # Spread replicas over nodes so one node's loss takes out as few as possible.
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: seeq-serve
              app.kubernetes.io/component: critic
          matchLabelKeys:
            - pod-template-hash
      containers:
        - name: seeq
          image: seeq-serve
          imagePullPolicy: IfNotPresent
          args: ["serve", "--config", "/etc/seeq/seeq.toml"]
          env:
            - name: SEEQ_DEVICE
              value: cpu
            - name: SEEQ_DTYPE
              value: f32
            - name: RUST_LOG
              value: info
            # One JSON object per line, for the cluster's log collector.
            - name: SEEQ_LOG_FORMAT
              value: json
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          # Native gRPC probes (grpc.health.v1, plaintext; with tls_cert/tls_key set use an exec probe with
          # grpc_health_probe -tls instead). Readiness services ("" or seeq.v1.CriticService) are SERVING only
          # with the model loaded and warmed up and the server not draining; "liveness" is SERVING while the
          # process and its backend thread are alive (a stalled backend fails readiness only).
          startupProbe:
            # Holds off liveness until the first model is loaded and warmed up: up to 60 x 10 s = 10 min.
            grpc:
              port: 50051
              service: seeq.v1.CriticService
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: seeq.v1.CriticService
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            # Restart only when the backend thread died (3 x 10 s in a row); a stalled one only fails readiness.
            grpc:
              port: 50051
              service: liveness
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              # Endpoint removal (EndpointSlices -> kube-proxy, DNS of the headless Service, clients'
              # resolvers) runs concurrently with the pod's termination. Serving normally for a few seconds
              # before SIGTERM lets it propagate, so no new connection lands on a server that already stopped
              # accepting. The image has coreutils' sleep.
              exec:
                command: ["sleep", "10"]
          resources:
            requests:
              # The model's matmuls use every core they get; size this to the node and the critic.
              cpu: "8"
              memory: 16Gi
              ephemeral-storage: 8Gi
            limits:
              # No CPU limit: CFS throttling would add latency spikes to every forward pass; the request
              # reserves what the scheduler needs to know.
              memory: 16Gi
              ephemeral-storage: 24Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/seeq
              readOnly: true
            - name: admin-token
              mountPath: /etc/seeq-secrets/admin
              readOnly: true
            - name: robot-tokens
              mountPath: /etc/seeq-secrets/robots
              readOnly: true
            - name: checkpoints
              mountPath: /var/lib/seeq/checkpoints
            # The root filesystem is read-only: the hub cache and /tmp are the only other writable places.
            - name: hf-cache
              mountPath: /var/cache/huggingface
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: seeq-config
            items:
              - key: seeq.toml
                path: seeq.toml
        # Secrets are created by the operator, never committed (deploy/README.md, "Secrets").
        - name: admin-token
          secret:
            secretName: seeq-admin-token
            defaultMode: 0440
            items:
              - key: token
                path: token
        - name: robot-tokens
          secret:
            secretName: seeq-robot-tokens
            defaultMode: 0440
            items:
              - key: tokens
                path: tokens
        - name: checkpoints
          persistentVolumeClaim:
            claimName: seeq-checkpoints
        # A hub-id checkpoint is downloaded here at each pod start (~12 GB for SeeQ-3B in f32).
        - name: hf-cache
          emptyDir:
            sizeLimit: 20Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
