#!/usr/bin/env python3
"""Renders every variant under deploy/k8s and validates what it renders. Run through deploy/validate.sh, which
installs the pinned kubernetes-validate into a venv first.

1. Render: each variant's kustomization.yaml is resolved here (`resources` files and directories, and the
   `images` transformer), without kustomize. Any other kustomize field is a finding: kubectl would apply it
   and this check would not see its effect. Every YAML file under deploy/k8s must be used by some
   kustomization (or live in optional/, which is validated on its own): nothing is left unchecked.
2. Schemas: every core resource against the Kubernetes JSON schemas (kubernetes-validate, strict: unknown
   fields are errors) for each version in KUBERNETES_VERSIONS. A core resource without a schema is a finding.
3. PodMonitor (a CRD the schemas do not cover): apiVersion, kind, known fields, selector and port names
   against the Deployment's pods.
4. Cross-checks between resources and against config/seeq.toml / src/config.rs: ports and probes, grace
   period vs drain_timeout_s, Service and PDB selectors, mounted config and secret files, the shared store,
   security context, GPU resources, the optional HPA, and the README's secret commands.

Exit 0 when there is no finding, 1 otherwise; every finding is printed as "deploy/validate: FAIL ...".
"""

import argparse
import copy
import os
import re
import sys
import tomllib

import kubernetes_validate
import yaml

# The oldest Kubernetes these manifests target (native gRPC probes are GA since 1.27; matchLabelKeys and
# unhealthyPodEvictionPolicy are on by default since 1.27) and the newest schema set the pinned
# kubernetes-validate ships, so an API removed in a newer release shows up too.
KUBERNETES_VERSIONS = ("1.30", "1.37")
REQUIRED_VARIANTS = ("gpu", "cpu")
KUSTOMIZATION_FILE = "kustomization.yaml"
SUPPORTED_KUSTOMIZE_FIELDS = {"apiVersion", "kind", "resources", "images"}
# Groups whose kinds the Kubernetes schemas cover (the core group has apiVersion "v1").
CORE_GROUPS = {"", "apps", "batch", "policy", "autoscaling", "networking.k8s.io", "rbac.authorization.k8s.io",
               "storage.k8s.io", "scheduling.k8s.io", "coordination.k8s.io", "discovery.k8s.io"}
# SEEQ_* variables that are not config keys but are read by `seeq serve` all the same.
EXTRA_SEEQ_ENV = {"SEEQ_CONFIG", "SEEQ_ROBOT_TOKENS", "SEEQ_LOG_FORMAT"}
READINESS_SERVICES = {"", "seeq.v1.CriticService"}
LIVENESS_SERVICE = "liveness"
CONFIG_PATH = "/etc/seeq/seeq.toml"
# Config keys that name files or directories the server reads (or, for the store, writes).
PATH_KEYS = ("robot_tokens_file", "admin_token_file", "tls_cert", "tls_key", "checkpoint_store")
DURATION = re.compile(r"^(\d+)(ms|s|m|h)$")
DURATION_SECONDS = {"ms": 0.001, "s": 1, "m": 60, "h": 3600}
PODMONITOR_ENDPOINT_FIELDS = {"port", "portNumber", "targetPort", "path", "scheme", "interval", "scrapeTimeout",
                              "honorLabels", "honorTimestamps", "relabelings", "metricRelabelings", "params",
                              "enableHttp2", "followRedirects", "filterRunning", "tlsConfig", "bearerTokenSecret",
                              "basicAuth", "authorization", "oauth2", "proxyUrl", "trackTimestampsStaleness"}
PODMONITOR_SPEC_FIELDS = {"selector", "namespaceSelector", "podMetricsEndpoints", "jobLabel", "podTargetLabels",
                          "sampleLimit", "targetLimit", "labelLimit", "labelNameLengthLimit",
                          "labelValueLengthLimit", "keepDroppedTargets", "attachMetadata", "scrapeProtocols",
                          "scrapeClass", "fallbackScrapeProtocol", "bodySizeLimit"}
RELABEL_FIELDS = {"sourceLabels", "separator", "targetLabel", "regex", "modulus", "replacement", "action"}
RELABEL_ACTIONS = {"replace", "keep", "drop", "keepequal", "dropequal", "hashmod", "labelmap", "labeldrop",
                   "labelkeep", "lowercase", "uppercase"}

failures = []
checks = 0


def fail(msg):
    failures.append(msg)
    print(f"deploy/validate: FAIL {msg}")


def check(ok, msg):
    """Counts one check; records msg as a finding when ok is false. Returns ok."""
    global checks
    checks += 1
    if not ok:
        fail(msg)
    return bool(ok)


def rid(res):
    meta = res.get("metadata") or {}
    ns = meta.get("namespace")
    return f"{res.get('kind')}/{(ns + '/') if ns else ''}{meta.get('name')}"


# ----------------------------------------------------------------------------------------------------- render
class Renderer:
    def __init__(self, k8s_dir):
        self.k8s_dir = os.path.abspath(k8s_dir)
        self.used_files = set()
        self.referenced_dirs = set()

    def rel(self, path):
        return os.path.relpath(path, os.path.dirname(os.path.dirname(self.k8s_dir)))

    def render(self, directory, stack=()):
        """The resources of the kustomization in directory, as (resource, source file) pairs."""
        directory = os.path.abspath(directory)
        kfile = os.path.join(directory, KUSTOMIZATION_FILE)
        for other in ("kustomization.yml", "Kustomization"):
            if os.path.exists(os.path.join(directory, other)):
                fail(f"{self.rel(directory)}: use {KUSTOMIZATION_FILE}, not {other}")
        if not os.path.isfile(kfile):
            fail(f"{self.rel(directory)}: no {KUSTOMIZATION_FILE}")
            return []
        self.used_files.add(kfile)
        try:
            doc = yaml.safe_load(open(kfile, encoding="utf-8"))
        except yaml.YAMLError as e:
            fail(f"{self.rel(kfile)}: not valid YAML: {e}")
            return []
        if not isinstance(doc, dict):
            fail(f"{self.rel(kfile)}: not a mapping")
            return []
        unknown = sorted(set(doc) - SUPPORTED_KUSTOMIZE_FIELDS)
        check(not unknown, f"{self.rel(kfile)}: kustomize field(s) {unknown} are not implemented by this renderer "
                           f"(only {sorted(SUPPORTED_KUSTOMIZE_FIELDS)}): kubectl would apply them unchecked")
        check(doc.get("apiVersion") == "kustomize.config.k8s.io/v1beta1" and doc.get("kind") == "Kustomization",
              f"{self.rel(kfile)}: apiVersion/kind must be kustomize.config.k8s.io/v1beta1 Kustomization")
        out = []
        entries = doc.get("resources") or []
        check(entries, f"{self.rel(kfile)}: no resources")
        for entry in entries:
            if not isinstance(entry, str) or re.match(r"^[a-z0-9+.-]+://|^github\.com/|^git@", entry):
                fail(f"{self.rel(kfile)}: resource {entry!r} is not a local path (remote bases are not allowed)")
                continue
            path = os.path.normpath(os.path.join(directory, entry))
            if os.path.commonpath([path, self.k8s_dir]) != self.k8s_dir:
                fail(f"{self.rel(kfile)}: resource {entry!r} is outside deploy/k8s")
                continue
            if os.path.isdir(path):
                if path in stack or path == directory:
                    fail(f"{self.rel(kfile)}: resource {entry!r} makes a cycle")
                    continue
                self.referenced_dirs.add(path)
                out.extend(self.render(path, stack + (directory,)))
            elif os.path.isfile(path):
                self.used_files.add(path)
                out.extend((res, path) for res in self.load_resources(path))
            else:
                fail(f"{self.rel(kfile)}: resource {entry!r} does not exist")
        for image in doc.get("images") or []:
            self.apply_image(image, out, kfile)
        return out

    def load_resources(self, path):
        try:
            docs = list(yaml.safe_load_all(open(path, encoding="utf-8")))
        except yaml.YAMLError as e:
            fail(f"{self.rel(path)}: not valid YAML: {e}")
            return []
        resources = []
        for i, res in enumerate(docs):
            if res is None:
                continue
            where = f"{self.rel(path)} (document {i + 1})"
            if not isinstance(res, dict):
                fail(f"{where}: not a mapping")
                continue
            meta = res.get("metadata")
            if not (isinstance(res.get("apiVersion"), str) and isinstance(res.get("kind"), str)
                    and isinstance(meta, dict) and isinstance(meta.get("name"), str)):
                fail(f"{where}: needs apiVersion, kind and metadata.name")
                continue
            resources.append(res)
        check(resources, f"{self.rel(path)}: holds no resource")
        return resources

    def apply_image(self, image, out, kfile):
        if not isinstance(image, dict) or not isinstance(image.get("name"), str):
            fail(f"{self.rel(kfile)}: images entry {image!r} needs a name")
            return
        unknown = sorted(set(image) - {"name", "newName", "newTag", "digest"})
        check(not unknown, f"{self.rel(kfile)}: images entry {image['name']!r} has unknown field(s) {unknown}")
        matched = 0
        for res, _ in out:
            for container in pod_containers(res):
                name, _, _ = split_image(str(container.get("image", "")))
                if name != image["name"]:
                    continue
                matched += 1
                _, tag, digest = split_image(container["image"])
                new = image.get("newName", name)
                if image.get("digest"):
                    container["image"] = f"{new}@{image['digest']}"
                elif image.get("newTag") is not None:
                    container["image"] = f"{new}:{image['newTag']}"
                else:
                    container["image"] = new + (f":{tag}" if tag else "") + (f"@{digest}" if digest else "")
        check(matched, f"{self.rel(kfile)}: images entry {image['name']!r} matches no container image")


def split_image(ref):
    """(name, tag, digest) of an image reference."""
    name, _, digest = ref.partition("@")
    tag = ""
    if ":" in name.rsplit("/", 1)[-1]:
        name, tag = name.rsplit(":", 1)
    return name, tag, digest


def pod_spec(res):
    if res.get("kind") in ("Deployment", "StatefulSet", "DaemonSet", "ReplicaSet", "Job"):
        return ((res.get("spec") or {}).get("template") or {}).get("spec") or {}
    if res.get("kind") == "Pod":
        return res.get("spec") or {}
    return None


def pod_containers(res):
    spec = pod_spec(res)
    if not spec:
        return []
    return [c for c in (spec.get("containers") or []) + (spec.get("initContainers") or []) if isinstance(c, dict)]


def discover_variants(k8s_dir):
    """Directories with a kustomization that no other kustomization uses as a resource."""
    kdirs, referenced = [], set()
    for dirpath, _, filenames in os.walk(k8s_dir):
        if KUSTOMIZATION_FILE in filenames:
            kdirs.append(os.path.abspath(dirpath))
            try:
                doc = yaml.safe_load(open(os.path.join(dirpath, KUSTOMIZATION_FILE), encoding="utf-8")) or {}
            except yaml.YAMLError:
                continue  # reported when rendered
            for entry in doc.get("resources") or [] if isinstance(doc, dict) else []:
                if isinstance(entry, str):
                    referenced.add(os.path.normpath(os.path.join(os.path.abspath(dirpath), entry)))
    return sorted(d for d in kdirs if d not in referenced)


# ---------------------------------------------------------------------------------------------------- schemas
def api_group(api_version):
    return api_version.rsplit("/", 1)[0] if "/" in api_version else ""


def validate_schema(res, where):
    for version in KUBERNETES_VERSIONS:
        try:
            got = kubernetes_validate.validate(copy.deepcopy(res), version, strict=True)
            check(got == version, f"{where}: {rid(res)} was checked against schema {got}, not {version}")
        except kubernetes_validate.ValidationError as e:
            path = ".".join(str(p) for p in e.path) or "(top level)"
            fail(f"{where}: {rid(res)} is invalid for Kubernetes {version}: {path}: {e.message}")
        except kubernetes_validate.SchemaNotFoundError as e:
            fail(f"{where}: {rid(res)}: {e.message}")
        except kubernetes_validate.utils.VersionNotSupportedError:
            fail(f"kubernetes-validate {kubernetes_validate.__version__} does not support Kubernetes {version}")


# ------------------------------------------------------------------------------------------------ serve config
def serve_keys(repo):
    """{key: env var} declared by src/config.rs's ServeArgs, and the keys of config/seeq.toml with values."""
    src = open(os.path.join(repo, "src/config.rs"), encoding="utf-8").read()
    block = re.search(r"layered_config!\s*\{\s*ServeArgs\s*=>\s*ServeConfig\s*\{(.*?)\n\}\}", src, re.S)
    declared = {}
    if check(block, "src/config.rs: cannot find the `layered_config! { ServeArgs => ServeConfig {` block"):
        # `key: Type = default, "ENV";` above `} optional {`, `key: Type, "ENV";` below it.
        for m in re.finditer(r'^\s*([a-z0-9_]+)\s*:\s*[^\n]*?,\s*"(SEEQ_[A-Z0-9_]+)"\s*;\s*$', block.group(1), re.M):
            declared[m.group(1)] = m.group(2)
        check(len(declared) >= 10, f"src/config.rs: read only {len(declared)} serve keys (did the parser break?)")
    with open(os.path.join(repo, "config/seeq.toml"), "rb") as f:
        defaults = tomllib.load(f)
    for key in defaults:
        check(key in declared, f"config/seeq.toml: key {key!r} is not declared in src/config.rs")
    return declared, defaults


def effective_config(configmap_toml, env, declared, defaults):
    """What the server runs with: env > ConfigMap file > defaults (config/seeq.toml)."""
    cfg = dict(defaults)
    cfg.update(configmap_toml)
    by_env = {v: k for k, v in declared.items()}
    for name, value in env.items():
        if name in by_env:
            cfg[by_env[name]] = value
    return cfg


def port_of(addr, key):
    m = re.match(r"^.*:(\d+)$", str(addr))
    check(m, f"{key} = {addr!r} has no port")
    return int(m.group(1)) if m else None


def int_of(value, what):
    try:
        return int(value)
    except (TypeError, ValueError):
        fail(f"{what} = {value!r} is not an integer")
        return None


# ------------------------------------------------------------------------------------------------- cross-checks
def selects(selector, labels):
    """True when a matchLabels-style selector (a dict) selects a pod with labels."""
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def check_variant(name, rendered, repo, declared, defaults, readme):
    where = f"variant {name}"
    by_kind = {}
    seen = set()
    for res, _ in rendered:
        key = (api_group(res["apiVersion"]), res["kind"], (res["metadata"].get("namespace") or ""),
               res["metadata"]["name"])
        check(key not in seen, f"{where}: {rid(res)} is defined twice")
        seen.add(key)
        by_kind.setdefault(res["kind"], []).append(res)

    deployments = by_kind.get("Deployment", [])
    if not check(len(deployments) == 1, f"{where}: expected exactly one Deployment, found {len(deployments)}"):
        return None
    dep = deployments[0]
    namespace = dep["metadata"].get("namespace")
    check(namespace, f"{where}: Deployment {dep['metadata']['name']} has no namespace")
    for res, src in rendered:
        if res["kind"] != "Namespace":
            check(res["metadata"].get("namespace") == namespace,
                  f"{where}: {rid(res)} ({os.path.relpath(src, repo)}) is not in namespace {namespace!r}")
    namespaces = [n["metadata"]["name"] for n in by_kind.get("Namespace", [])]
    check(namespace in namespaces, f"{where}: namespace {namespace!r} is not created by the variant")

    spec = dep.get("spec") or {}
    pod = pod_spec(dep)
    pod_labels = ((spec.get("template") or {}).get("metadata") or {}).get("labels") or {}
    check(selects((spec.get("selector") or {}).get("matchLabels"), pod_labels),
          f"{where}: the Deployment's selector does not select its own pod template labels")
    containers = {c.get("name"): c for c in pod.get("containers") or []}
    seeq = containers.get("seeq")
    if not check(seeq, f"{where}: no container named 'seeq' in the Deployment"):
        return None

    # The image: pinned, not :latest.
    _, tag, digest = split_image(seeq.get("image", ""))
    check((tag and tag != "latest") or digest, f"{where}: container image {seeq.get('image')!r} has no pinned tag")

    # The config file: mounted where --config points, from the ConfigMap in this variant.
    args = (seeq.get("command") or []) + (seeq.get("args") or [])
    check(args[:1] == ["serve"] and "--config" in args and args[args.index("--config") + 1:][:1] == [CONFIG_PATH],
          f"{where}: the container must run `serve --config {CONFIG_PATH}` (args are {args})")
    volumes = {v.get("name"): v for v in pod.get("volumes") or []}
    mounts = seeq.get("volumeMounts") or []
    for m in mounts:
        check(m.get("name") in volumes, f"{where}: volumeMount {m.get('mountPath')} uses undefined volume {m.get('name')!r}")
    configmaps = {c["metadata"]["name"]: c for c in by_kind.get("ConfigMap", [])}
    toml_text = mounted_file_source(CONFIG_PATH, mounts, volumes, configmaps, where)
    configmap_toml = {}
    if toml_text is not None:
        try:
            configmap_toml = tomllib.loads(toml_text)
        except tomllib.TOMLDecodeError as e:
            fail(f"{where}: the mounted seeq.toml does not parse: {e}")
    known = set(declared) | set(defaults)
    for key in configmap_toml:
        check(key in known, f"{where}: seeq.toml key {key!r} is not a serve key (the server rejects unknown keys)")

    env = {}
    for e in seeq.get("env") or []:
        if "value" in e:
            env[e["name"]] = str(e["value"])
        elif e.get("name", "").startswith("SEEQ_"):
            fail(f"{where}: env {e.get('name')} uses valueFrom; this check cannot see its value")
    known_env = set(declared.values()) | EXTRA_SEEQ_ENV
    for var in env:
        if var.startswith("SEEQ_"):
            check(var in known_env, f"{where}: env {var} is not a serve setting")
    cfg = effective_config(configmap_toml, env, declared, defaults)

    # Ports: container ports, probes, Services and PodMonitor against the effective config.
    grpc_port = port_of(cfg.get("grpc_addr"), "grpc_addr")
    metrics_port = port_of(cfg.get("metrics_addr"), "metrics_addr")
    default_grpc, default_metrics = port_of(defaults.get("grpc_addr"), "grpc_addr"), port_of(defaults.get("metrics_addr"), "metrics_addr")
    check(grpc_port == default_grpc and metrics_port == default_metrics,
          f"{where}: the fleet config moves the ports ({grpc_port}, {metrics_port}) away from config/seeq.toml's "
          f"({default_grpc}, {default_metrics}), which the images EXPOSE")
    ports = {p.get("name"): p for p in seeq.get("ports") or []}
    check(set(ports) == {"grpc", "metrics"}, f"{where}: container ports are named {sorted(map(str, ports))}, "
                                             f"expected grpc and metrics")
    check((ports.get("grpc") or {}).get("containerPort") == grpc_port,
          f"{where}: container port grpc is {(ports.get('grpc') or {}).get('containerPort')}, the server listens on {grpc_port}")
    check((ports.get("metrics") or {}).get("containerPort") == metrics_port,
          f"{where}: container port metrics is {(ports.get('metrics') or {}).get('containerPort')}, the server listens on {metrics_port}")
    check_probes(where, seeq, grpc_port)

    # Shutdown: preStop sleep, then SIGTERM and the drain; all inside the grace period.
    pre_stop = ((seeq.get("lifecycle") or {}).get("preStop") or {})
    sleep_s = None
    command = (pre_stop.get("exec") or {}).get("command")
    if pre_stop.get("sleep"):
        sleep_s = int_of(pre_stop["sleep"].get("seconds"), f"{where}: preStop sleep.seconds")
    elif command and len(command) == 2 and command[0] in ("sleep", "/bin/sleep"):
        sleep_s = int_of(command[1], f"{where}: preStop `sleep` argument")
    check(sleep_s and sleep_s > 0, f"{where}: the container needs a preStop sleep (exec [sleep, N] or sleep.seconds), "
                                   f"got {pre_stop or 'none'}")
    drain = int_of(cfg.get("drain_timeout_s"), "drain_timeout_s")
    grace = pod.get("terminationGracePeriodSeconds")
    if check(isinstance(grace, int), f"{where}: terminationGracePeriodSeconds is not set") and drain is not None:
        check(grace > drain, f"{where}: terminationGracePeriodSeconds {grace} is not above drain_timeout_s {drain}")
        check(grace > (sleep_s or 0) + drain,
              f"{where}: terminationGracePeriodSeconds {grace} does not cover preStop sleep {sleep_s} s + "
              f"drain_timeout_s {drain} s")

    # Files the config names must be mounted; the store read-write from a ReadWriteMany PVC of the variant.
    pvcs = {p["metadata"]["name"]: p for p in by_kind.get("PersistentVolumeClaim", [])}
    secret_refs = {}
    for key in PATH_KEYS:
        path = str(cfg.get(key) or "")
        if not path:
            check(key not in ("checkpoint_store", "admin_token_file"),
                  f"{where}: {key} is empty: a fleet needs it (shared store / admin service)")
            continue
        mount = covering_mount(path, mounts)
        if not check(mount, f"{where}: {key} = {path!r} is on no mounted volume (the root filesystem is read-only)"):
            continue
        volume = volumes.get(mount.get("name")) or {}
        if key == "checkpoint_store":
            claim = (volume.get("persistentVolumeClaim") or {}).get("claimName")
            check(claim in pvcs, f"{where}: checkpoint_store {path!r} is not on a PVC of this variant (volume {mount.get('name')!r})")
            check(not mount.get("readOnly"), f"{where}: the checkpoint store is mounted read-only; pushes write into it")
            if claim in pvcs:
                modes = (pvcs[claim].get("spec") or {}).get("accessModes") or []
                check("ReadWriteMany" in modes, f"{where}: PVC {claim} is {modes}; every replica mounts the same "
                                                f"store, so it must be ReadWriteMany")
        else:
            secret = volume.get("secret")
            if check(secret, f"{where}: {key} = {path!r} is not on a Secret volume"):
                rel = os.path.relpath(path, mount["mountPath"])
                items = {i.get("path"): i.get("key") for i in secret.get("items") or []}
                check(not items or rel in items,
                      f"{where}: {key} = {path!r}: Secret {secret.get('secretName')} projects {sorted(items)}, not {rel!r}")
                secret_refs[secret.get("secretName")] = items.get(rel, rel)
                check(not secret.get("optional"), f"{where}: Secret {secret.get('secretName')} is optional; "
                                                  f"a missing token file must stop the pod, not turn auth off")
    for secret_name, key in secret_refs.items():
        check(not any(s["metadata"]["name"] == secret_name for s in by_kind.get("Secret", [])),
              f"{where}: Secret {secret_name} is committed in the manifests; the operator creates it")
        check(re.search(rf"create secret generic {re.escape(secret_name)}\b[^\n]*--from-file={re.escape(key)}=", readme),
              f"{where}: deploy/README.md has no `kubectl create secret generic {secret_name} --from-file={key}=...`")
    check(not by_kind.get("Secret"), f"{where}: the manifests contain Secret(s); secrets are created by the operator")

    # Writable paths with a read-only root: /tmp (demo model, temp files) and HF_HOME (hub cache).
    for path in ("/tmp", env.get("HF_HOME", "/var/cache/huggingface")):
        m = covering_mount(path, mounts) or {}
        volume = volumes.get(m.get("name")) or {}
        check(not m.get("readOnly") and ("emptyDir" in volume or "persistentVolumeClaim" in volume),
              f"{where}: {path} needs a writable volume (emptyDir or PVC): the root filesystem is read-only")
    check_security(where, pod, seeq)
    check_resources(where, seeq, cfg)

    # Services and the PDB select the pods; the headless one lists only ready pods.
    services = {s["metadata"]["name"]: s for s in by_kind.get("Service", [])}
    headless = [s for s in services.values() if (s.get("spec") or {}).get("clusterIP") == "None"]
    regular = [s for s in services.values() if (s.get("spec") or {}).get("clusterIP") != "None"]
    check(len(headless) == 1, f"{where}: expected one headless Service (clusterIP: None), found {len(headless)}")
    check(len(regular) == 1, f"{where}: expected one regular Service, found {len(regular)}")
    for svc in services.values():
        sspec = svc.get("spec") or {}
        check(selects(sspec.get("selector"), pod_labels),
              f"{where}: Service {svc['metadata']['name']} does not select the Deployment's pods")
        grpc_ports = [p for p in sspec.get("ports") or [] if p.get("port") == grpc_port]
        check(grpc_ports, f"{where}: Service {svc['metadata']['name']} does not serve port {grpc_port}")
        for p in sspec.get("ports") or []:
            target = p.get("targetPort", p.get("port"))
            resolved = (ports.get(target) or {}).get("containerPort") if isinstance(target, str) else target
            check(resolved in (grpc_port, metrics_port),
                  f"{where}: Service {svc['metadata']['name']} port {p.get('port')} targets {target!r}, no container port")
            if p.get("port") == grpc_port:
                check(resolved == grpc_port, f"{where}: Service {svc['metadata']['name']} port {grpc_port} targets "
                                             f"{target!r}, not the gRPC container port")
    for svc in headless:
        check(not (svc.get("spec") or {}).get("publishNotReadyAddresses"),
              f"{where}: headless Service {svc['metadata']['name']} publishes not-ready pods: clients would call "
              f"replicas that are loading or draining")
    pdbs = by_kind.get("PodDisruptionBudget", [])
    check(len(pdbs) == 1, f"{where}: expected one PodDisruptionBudget, found {len(pdbs)}")
    replicas = spec.get("replicas", 1)
    for pdb in pdbs:
        pspec = pdb.get("spec") or {}
        check(selects((pspec.get("selector") or {}).get("matchLabels"), pod_labels),
              f"{where}: PodDisruptionBudget {pdb['metadata']['name']} does not select the Deployment's pods")
        if isinstance(pspec.get("minAvailable"), int):
            check(pspec["minAvailable"] < replicas, f"{where}: PDB minAvailable {pspec['minAvailable']} >= replicas "
                                                    f"{replicas} blocks every node drain")
        if isinstance(pspec.get("maxUnavailable"), int):
            check(pspec["maxUnavailable"] >= 1, f"{where}: PDB maxUnavailable 0 blocks every node drain")
    check(replicas >= 2, f"{where}: replicas {replicas}: one replica cannot roll or drain without an outage")
    sa = pod.get("serviceAccountName")
    if sa:
        check(any(s["metadata"]["name"] == sa for s in by_kind.get("ServiceAccount", [])),
              f"{where}: ServiceAccount {sa} is not in the variant")

    podmonitors = by_kind.get("PodMonitor", [])
    check(len(podmonitors) == 1, f"{where}: expected one PodMonitor, found {len(podmonitors)}")
    for pm in podmonitors:
        check_podmonitor(where, pm, namespace, pod_labels, ports, metrics_port)
    return dep


def mounted_file_source(path, mounts, volumes, configmaps, where):
    """The text of the ConfigMap key that ends up at path in the container, or None (a finding)."""
    mount = covering_mount(path, mounts)
    if not check(mount, f"{where}: nothing is mounted at {path}"):
        return None
    volume = volumes.get(mount.get("name")) or {}
    cm = volume.get("configMap")
    if not check(cm, f"{where}: {path} is not mounted from a ConfigMap"):
        return None
    if mount.get("subPath"):
        check(os.path.normpath(mount["mountPath"]) == path, f"{where}: subPath mount {mount['mountPath']} is not {path}")
        rel = mount["subPath"]
    else:
        rel = os.path.relpath(path, mount["mountPath"])
    items = {i.get("path"): i.get("key") for i in cm.get("items") or []}
    key = items.get(rel) if items else rel
    configmap = configmaps.get(cm.get("name"))
    if not check(configmap, f"{where}: ConfigMap {cm.get('name')} (mounted at {mount['mountPath']}) is not in the variant"):
        return None
    text = (configmap.get("data") or {}).get(key)
    check(text is not None, f"{where}: ConfigMap {cm.get('name')} has no key {key!r} for {path}")
    return text


def covering_mount(path, mounts):
    """The most specific volumeMount whose mountPath contains path."""
    best = None
    for m in mounts:
        mp = os.path.normpath(m.get("mountPath", ""))
        if path == mp or path.startswith(mp.rstrip("/") + "/"):
            if best is None or len(mp) > len(os.path.normpath(best["mountPath"])):
                best = m
    return best


def check_probes(where, container, grpc_port):
    probes = {k: container.get(k) for k in ("startupProbe", "readinessProbe", "livenessProbe")}
    for kind, probe in probes.items():
        if not check(isinstance(probe, dict), f"{where}: no {kind}"):
            continue
        grpc = probe.get("grpc")
        if not check(isinstance(grpc, dict), f"{where}: {kind} is not a native gRPC probe"):
            continue
        check(grpc.get("port") == grpc_port, f"{where}: {kind} probes port {grpc.get('port')}, gRPC listens on {grpc_port}")
        service = grpc.get("service", "")
        if kind == "livenessProbe":
            check(service == LIVENESS_SERVICE, f"{where}: livenessProbe asks service {service!r}, not {LIVENESS_SERVICE!r} "
                                               f"(readiness services go NOT_SERVING while draining or loading: a restart loop)")
        else:
            check(service in READINESS_SERVICES, f"{where}: {kind} asks service {service!r}, not one of "
                                                 f"{sorted(READINESS_SERVICES)}")
        check(probe.get("timeoutSeconds", 1) < probe.get("periodSeconds", 10),
              f"{where}: {kind} timeoutSeconds is not below periodSeconds")
    startup = probes.get("startupProbe") or {}
    check(startup.get("failureThreshold", 3) * startup.get("periodSeconds", 10) >= 300,
          f"{where}: the startupProbe allows under 5 minutes for loading and warming up a critic")


def check_security(where, pod, container):
    psc = pod.get("securityContext") or {}
    csc = container.get("securityContext") or {}
    check(psc.get("runAsNonRoot") or csc.get("runAsNonRoot"), f"{where}: runAsNonRoot is not set")
    uid = csc.get("runAsUser", psc.get("runAsUser"))
    check(isinstance(uid, int) and uid != 0, f"{where}: runAsUser is {uid!r}, not a non-root uid")
    check(csc.get("readOnlyRootFilesystem") is True, f"{where}: readOnlyRootFilesystem is not true")
    check(csc.get("allowPrivilegeEscalation") is False, f"{where}: allowPrivilegeEscalation is not false")
    check("ALL" in ((csc.get("capabilities") or {}).get("drop") or []), f"{where}: capabilities do not drop ALL")
    seccomp = (csc.get("seccompProfile") or psc.get("seccompProfile") or {}).get("type")
    check(seccomp in ("RuntimeDefault", "Localhost"), f"{where}: seccompProfile is {seccomp!r}, not RuntimeDefault")
    check(pod.get("automountServiceAccountToken") is False, f"{where}: the pod mounts an API token it never uses")


def check_resources(where, container, cfg):
    res = container.get("resources") or {}
    requests, limits = res.get("requests") or {}, res.get("limits") or {}
    check("cpu" in requests and "memory" in requests, f"{where}: resources.requests needs cpu and memory")
    check("memory" in limits, f"{where}: resources.limits needs memory")
    device = str(cfg.get("device", "cpu"))
    gpus = limits.get("nvidia.com/gpu")
    if device.startswith("cuda"):
        check(str(gpus) == "1", f"{where}: device {device!r} but limits nvidia.com/gpu is {gpus!r}, not 1")
        check(str(cfg.get("dtype")) in ("bf16", "f16"), f"{where}: on CUDA serve bf16 or f16, not {cfg.get('dtype')!r}")
    else:
        check(gpus is None and "nvidia.com/gpu" not in requests,
              f"{where}: device {device!r} yet the pod asks for a GPU")
        check(str(cfg.get("dtype")) != "bf16", f"{where}: bf16 needs CUDA, and device is {device!r}")


def check_podmonitor(where, pm, namespace, pod_labels, ports, metrics_port):
    name = f"PodMonitor {pm['metadata']['name']}"
    check(pm.get("apiVersion") == "monitoring.coreos.com/v1", f"{where}: {name} apiVersion is {pm.get('apiVersion')!r}")
    check(set(pm) <= {"apiVersion", "kind", "metadata", "spec"}, f"{where}: {name} has unknown top-level fields")
    spec = pm.get("spec") or {}
    unknown = sorted(set(spec) - PODMONITOR_SPEC_FIELDS)
    check(not unknown, f"{where}: {name} spec has unknown field(s) {unknown}")
    selector = spec.get("selector") or {}
    check(set(selector) <= {"matchLabels", "matchExpressions"} and selects(selector.get("matchLabels"), pod_labels),
          f"{where}: {name} selector does not select the Deployment's pods")
    ns_sel = spec.get("namespaceSelector")
    if ns_sel is not None:
        check(ns_sel.get("any") or namespace in (ns_sel.get("matchNames") or []),
              f"{where}: {name} namespaceSelector does not include {namespace!r}")
    endpoints = spec.get("podMetricsEndpoints")
    if not check(isinstance(endpoints, list) and endpoints, f"{where}: {name} has no podMetricsEndpoints"):
        return
    for i, ep in enumerate(endpoints):
        epw = f"{where}: {name} podMetricsEndpoints[{i}]"
        unknown = sorted(set(ep) - PODMONITOR_ENDPOINT_FIELDS)
        check(not unknown, f"{epw} has unknown field(s) {unknown}")
        port = ep.get("port")
        check(isinstance(port, str) and port in ports, f"{epw}: port {port!r} names no container port of the pod")
        check((ports.get(port) or {}).get("containerPort") == metrics_port,
              f"{epw}: port {port!r} is not the metrics port {metrics_port}")
        check(ep.get("path", "/metrics") == "/metrics", f"{epw}: path {ep.get('path')!r} is not /metrics")
        check(ep.get("scheme", "http") == "http", f"{epw}: the metrics listener speaks plain http")
        seconds = {}
        for field in ("interval", "scrapeTimeout"):
            if field in ep:
                m = DURATION.match(str(ep[field]))
                if check(m, f"{epw}: {field} {ep[field]!r} is not a Prometheus duration"):
                    seconds[field] = int(m.group(1)) * DURATION_SECONDS[m.group(2)]
        if len(seconds) == 2:
            check(seconds["scrapeTimeout"] <= seconds["interval"], f"{epw}: scrapeTimeout exceeds interval")
        for j, rl in enumerate((ep.get("relabelings") or []) + (ep.get("metricRelabelings") or [])):
            check(isinstance(rl, dict) and set(rl) <= RELABEL_FIELDS, f"{epw}: relabeling {j} has unknown fields")
            check(str(rl.get("action", "replace")).lower() in RELABEL_ACTIONS, f"{epw}: relabeling {j} action {rl.get('action')!r}")
            if str(rl.get("action", "replace")).lower() == "replace":
                check(rl.get("targetLabel"), f"{epw}: replace relabeling {j} has no targetLabel")


def check_optional(repo, k8s_dir, deployments):
    """deploy/k8s/optional/*.yaml: schemas, and what they point at against every variant's Deployment."""
    optional = os.path.join(k8s_dir, "optional")
    files = sorted(f for f in os.listdir(optional) if f.endswith((".yaml", ".yml"))) if os.path.isdir(optional) else []
    count = 0
    sources = source_metric_names(repo)
    for f in files:
        path = os.path.join(optional, f)
        for res in Renderer(k8s_dir).load_resources(path):
            count += 1
            where = os.path.relpath(path, repo)
            if check(api_group(res["apiVersion"]) in CORE_GROUPS, f"{where}: {rid(res)} is not a core resource"):
                validate_schema(res, where)
            if res["kind"] != "HorizontalPodAutoscaler":
                continue
            ref = (res.get("spec") or {}).get("scaleTargetRef") or {}
            for variant, dep in deployments.items():
                check(ref.get("kind") == "Deployment" and ref.get("apiVersion") == dep["apiVersion"]
                      and ref.get("name") == dep["metadata"]["name"]
                      and res["metadata"].get("namespace") == dep["metadata"].get("namespace"),
                      f"{where}: {rid(res)} does not target variant {variant}'s Deployment")
                replicas = (dep.get("spec") or {}).get("replicas", 1)
                check(res["spec"].get("minReplicas", 1) <= replicas <= res["spec"].get("maxReplicas", 0),
                      f"{where}: variant {variant}'s {replicas} replicas are outside the HPA's range")
            for metric in res["spec"].get("metrics") or []:
                mname = ((metric.get(metric.get("type", "").lower()) or {}).get("metric") or {}).get("name")
                if metric.get("type") in ("Pods", "Object", "External"):
                    check(mname in sources, f"{where}: metric {mname!r} is not one the server exports (src/)")
    return count


def source_metric_names(repo):
    names = set()
    for dirpath, _, filenames in os.walk(os.path.join(repo, "src")):
        for f in filenames:
            if f.endswith(".rs"):
                names.update(re.findall(r'"((?:seeq|process)_[a-z0-9_]+)"', open(os.path.join(dirpath, f), encoding="utf-8").read()))
    return names


def check_orphans(repo, k8s_dir, used_files):
    optional = os.path.join(os.path.abspath(k8s_dir), "optional")
    for dirpath, _, filenames in os.walk(k8s_dir):
        for f in filenames:
            path = os.path.abspath(os.path.join(dirpath, f))
            if os.path.commonpath([path, optional]) == optional:
                continue
            if f.endswith((".yaml", ".yml", ".json")):
                check(path in used_files, f"{os.path.relpath(path, repo)} is used by no kustomization: it would never "
                                          f"be applied or checked")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repo", default=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    parser.add_argument("--k8s-dir", help="manifests to check (default: REPO/deploy/k8s)")
    parser.add_argument("--readme", help="runbook to check the secret commands in (default: REPO/deploy/README.md)")
    parser.add_argument("--out", help="also write each variant's rendered manifests to OUT/<variant>.yaml")
    opts = parser.parse_args()
    repo = os.path.abspath(opts.repo)
    k8s_dir = os.path.abspath(opts.k8s_dir or os.path.join(repo, "deploy/k8s"))
    readme_path = opts.readme or os.path.join(repo, "deploy/README.md")
    readme = open(readme_path, encoding="utf-8").read() if os.path.isfile(readme_path) else ""
    check(readme, f"{readme_path} is missing or empty")
    print(f"deploy/validate: kubernetes-validate {kubernetes_validate.__version__}, Kubernetes "
          f"{' and '.join(KUBERNETES_VERSIONS)} (strict)")

    declared, defaults = serve_keys(repo)
    variants = discover_variants(k8s_dir)
    names = [os.path.relpath(v, k8s_dir) for v in variants]
    for required in REQUIRED_VARIANTS:
        check(required in names, f"deploy/k8s: no {required} variant (found {names})")
    used, deployments = set(), {}
    for variant, name in zip(variants, names):
        renderer = Renderer(k8s_dir)
        rendered = renderer.render(variant)
        used |= renderer.used_files
        before, core, crds = len(failures), 0, 0
        for res, src in rendered:
            where = os.path.relpath(src, repo)
            group = api_group(res["apiVersion"])
            if group in CORE_GROUPS:
                core += 1
                validate_schema(res, where)
            elif res["kind"] == "PodMonitor":
                crds += 1  # checked structurally in check_variant
            else:
                fail(f"{where}: {rid(res)} is a custom resource this validator has no check for")
        dep = check_variant(name, rendered, repo, declared, defaults, readme)
        if dep is not None:
            deployments[name] = dep
        if opts.out:
            os.makedirs(opts.out, exist_ok=True)
            with open(os.path.join(opts.out, f"{name}.yaml"), "w", encoding="utf-8") as f:
                yaml.safe_dump_all([r for r, _ in rendered], f, sort_keys=False)
        status = "ok" if len(failures) == before else f"{len(failures) - before} finding(s)"
        print(f"deploy/validate: variant {name}: {len(rendered)} resources ({core} schema-validated, {crds} "
              f"PodMonitor checked structurally): {status}")
    optional = check_optional(repo, k8s_dir, deployments)
    print(f"deploy/validate: optional/: {optional} resource(s) validated against the schemas and the variants")
    check_orphans(repo, k8s_dir, used)
    if failures:
        print(f"deploy/validate: {len(failures)} finding(s) in {checks} checks")
        sys.exit(1)
    print(f"deploy/validate: ok ({len(variants)} variants, {checks} checks)")


if __name__ == "__main__":
    main()
