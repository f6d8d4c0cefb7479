# seeq.toml for the fleet, mounted at /etc/seeq (the image's --config path). Keys left out keep the defaults
# documented in config/seeq.toml. Every key can also be set per Deployment with a SEEQ_* env var (env wins over
# this file), which is how the variants set device and dtype.
#
# The server reads this file once at start: after editing it, `kubectl -n seeq rollout restart deployment/seeq`.
# deploy/validate.sh checks that every key here is a known serve key, that the ports match the probes and
# container ports, that the files named here are mounted, and that drain_timeout_s fits in the pod's grace period.
apiVersion: v1
kind: ConfigMap
metadata:
  name: seeq-config
  namespace: seeq
  labels:
    app.kubernetes.io/name: seeq-serve
    app.kubernetes.io/part-of: seeq
data:
  seeq.toml: |
    grpc_addr = "0.0.0.0:50051"
    metrics_addr = "0.0.0.0:9464"

    # The critic served until the first push/activation: a hub id (owner/name[@revision], downloaded into
    # HF_HOME at start) or a directory on a volume you mount. Empty: the built-in DEMO model (random weights).
    # Once a version is activated in the shared store, every replica (and every replica started later) serves
    # the recorded version instead.
    checkpoint = ""

    # Batching and queue (config/seeq.toml explains each).
    max_batch_size = 16
    max_batch_delay_ms = 5
    max_queue = 256

    # Auth: both files come from Secrets the operator creates (deploy/README.md, "Secrets").
    robot_tokens_file = "/etc/seeq-secrets/robots/tokens"
    admin_token_file = "/etc/seeq-secrets/admin/token"

    # The shared ReadWriteMany checkpoint store (PVC seeq-checkpoints). Every replica re-reads its activated
    # version every store_poll_s seconds and converges on it.
    checkpoint_store = "/var/lib/seeq/checkpoints"
    store_poll_s = 5

    # Connection lifetime: behind the regular Service, kube-proxy balances connections, not calls; closing each
    # connection after max_connection_age_s (GOAWAY, then max_connection_age_grace_s for calls in flight) makes
    # clients reconnect and re-spread over the replicas, and re-resolve DNS with the headless Service.
    max_connection_age_s = 300
    max_connection_age_grace_s = 30
    # HTTP/2 pings detect dead peers (a robot that vanished, a half-open NAT entry) long before TCP would.
    http2_keepalive_interval_s = 30
    http2_keepalive_timeout_s = 10

    # Traces: OpenTelemetry over OTLP/gRPC to the cluster's collector, for example
    # "http://otel-collector.observability:4317". One trace per call (spans preprocess, queue, prefix, decode,
    # suffix; a child of the caller's W3C traceparent). Empty: no traces.
    otlp_endpoint = ""

    # On SIGTERM: stop accepting, finish in-flight requests for up to this long, exit 0. The Deployment's
    # terminationGracePeriodSeconds must exceed preStop sleep + this (validated).
    drain_timeout_s = 30

