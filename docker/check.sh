#!/usr/bin/env bash
# Checks docker/Dockerfile, docker/compose.yaml and docker/prometheus.yml without a Docker engine (none runs on
# the development machines). It cannot build the image; it catches what breaks silently when files move:
#
#   Dockerfile     every COPY/ADD source from the build context (the repo root) exists and is not excluded by
#                  .dockerignore; every COPY --from names an earlier stage; EXPOSE matches the ports in
#                  config/seeq.toml; ENTRYPOINT and CMD are as documented.
#   compose.yaml   parses as YAML (with PyYAML when python3 has it, else a line-based structural check), has
#                  only known top-level keys, services seeq and prometheus, a build context/dockerfile that
#                  exist, the ports, bind-mount sources that exist and named volumes that are declared.
#   prometheus.yml parses, and scrapes seeq:9464 at /metrics every 5s.
#
# Usage: bash docker/check.sh    (exit 0: all good; 1: a finding, each printed as "docker/check: FAIL ...")
set -euo pipefail
cd "$(dirname "$0")/.."
exec python3 - "$@" <<'PY'
import json
import os
import re
import shlex
import sys
from glob import glob

ROOT = os.getcwd()
DOCKERFILE = "docker/Dockerfile"
COMPOSE = "docker/compose.yaml"
PROMETHEUS = "docker/prometheus.yml"
failures = []


def fail(msg):
    failures.append(msg)
    print(f"docker/check: FAIL {msg}")


try:
    import yaml  # PyYAML
except ImportError:
    yaml = None


# ------------------------------------------------------------------------------------------------ .dockerignore
def dockerignore_rules():
    rules = []
    path = os.path.join(ROOT, ".dockerignore")
    if not os.path.exists(path):
        return rules
    for line in open(path, encoding="utf-8"):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pat = line[1:].strip() if negate else line
        pat = os.path.normpath(pat.lstrip("/")).replace(os.sep, "/")
        rules.append((negate, pattern_regex(pat)))
    return rules


def pattern_regex(pat):
    """Docker's .dockerignore syntax (Go filepath.Match plus '**'), as a regex over '/'-separated paths."""
    out, i = "", 0
    while i < len(pat):
        c = pat[i]
        if pat.startswith("**", i):
            i += 2
            if pat.startswith("/", i):  # '**/' : zero or more directories
                i += 1
                out += "(?:.*/)?"
            else:
                out += ".*"
            continue
        if c == "*":
            out += "[^/]*"
        elif c == "?":
            out += "[^/]"
        elif c == "[":
            j = pat.find("]", i)
            if j < 0:
                out += re.escape(c)
            else:
                body = pat[i + 1 : j]
                if body.startswith("^") or body.startswith("!"):
                    body = "^" + body[1:]
                out += "[" + body + "]"
                i = j
        elif c == "\\" and i + 1 < len(pat):
            i += 1
            out += re.escape(pat[i])
        else:
            out += re.escape(c)
        i += 1
    return re.compile("^" + out + "$")


RULES = dockerignore_rules()


def ignored(rel):
    """True when .dockerignore keeps rel (or a directory above it) out of the build context."""
    parts = rel.split("/")
    excluded = False
    for negate, rx in RULES:
        # A pattern matching a parent directory excludes everything below it.
        if any(rx.match("/".join(parts[: k + 1])) for k in range(len(parts))):
            excluded = not negate
    return excluded


def context_files_under(rel):
    base = os.path.join(ROOT, rel)
    for dirpath, dirnames, filenames in os.walk(base):
        for name in filenames:
            yield os.path.relpath(os.path.join(dirpath, name), ROOT).replace(os.sep, "/")


# --------------------------------------------------------------------------------------------------- Dockerfile
def dockerfile_instructions(path):
    """(line number, INSTRUCTION, rest) with continuations joined and comments dropped."""
    out, buf, start = [], "", None
    for n, raw in enumerate(open(path, encoding="utf-8"), 1):
        line = raw.rstrip("\n")
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if buf and line.lstrip().startswith("#"):
            continue  # comment lines inside a continuation are skipped by Docker too
        if start is None:
            start = n
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((start, word.upper(), rest.strip()))
        buf, start = "", None
    if buf:
        fail(f"{path}: the file ends inside a line continuation")
    return out


def exec_form(rest):
    try:
        value = json.loads(rest)
    except ValueError:
        return None
    return value if isinstance(value, list) and all(isinstance(v, str) for v in value) else None


def check_dockerfile():
    path = os.path.join(ROOT, DOCKERFILE)
    if not os.path.isfile(path):
        fail(f"{DOCKERFILE} is missing")
        return
    stages, exposed, entrypoint, cmd, copies = [], set(), None, None, 0
    for line, ins, rest in dockerfile_instructions(path):
        where = f"{DOCKERFILE}:{line}"
        if ins == "FROM":
            m = re.match(r"^(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?\s*$", rest, re.I)
            if not m:
                fail(f"{where}: cannot read FROM {rest!r}")
                continue
            stages.append(m.group(2).lower() if m.group(2) else str(len(stages)))
        elif not stages and ins not in ("ARG",):
            fail(f"{where}: {ins} before the first FROM")
        elif ins in ("COPY", "ADD"):
            copies += 1
            args = exec_form(rest)
            if args is None:
                args = shlex.split(rest)
            flags = {}
            while args and args[0].startswith("--"):
                key, _, val = args.pop(0)[2:].partition("=")
                flags[key] = val
            if len(args) < 2:
                fail(f"{where}: {ins} needs a source and a destination")
                continue
            sources = args[:-1]
            if "from" in flags:
                if flags["from"].lower() not in stages[:-1]:
                    fail(f"{where}: COPY --from={flags['from']} is not an earlier stage ({', '.join(stages[:-1])})")
                continue
            for src in sources:
                if ins == "ADD" and re.match(r"^(https?|git)://|^git@", src):
                    continue
                rel = os.path.normpath(src.lstrip("/")).replace(os.sep, "/")
                if rel.startswith(".."):
                    fail(f"{where}: {ins} source {src!r} is outside the build context")
                    continue
                matches = sorted(glob(os.path.join(ROOT, rel))) if re.search(r"[*?\[]", rel) else (
                    [os.path.join(ROOT, rel)] if os.path.lexists(os.path.join(ROOT, rel)) else [])
                if not matches:
                    fail(f"{where}: {ins} source {src!r} does not exist in the repo")
                    continue
                for m in matches:
                    mrel = os.path.relpath(m, ROOT).replace(os.sep, "/")
                    if mrel != "." and ignored(mrel):
                        fail(f"{where}: {ins} source {mrel!r} is excluded by .dockerignore")
                    elif os.path.isdir(m) and not any(not ignored(f) for f in context_files_under(mrel)):
                        fail(f"{where}: {ins} source directory {mrel!r} is empty in the build context")
        elif ins == "EXPOSE":
            exposed.update(p.split("/")[0] for p in rest.split())
        elif ins == "ENTRYPOINT":
            entrypoint = exec_form(rest)
        elif ins == "CMD":
            cmd = exec_form(rest)
    if not stages:
        fail(f"{DOCKERFILE}: no FROM")
    if copies == 0:
        fail(f"{DOCKERFILE}: no COPY at all (did the parser break?)")
    want_ports = config_ports()
    if exposed != want_ports:
        fail(f"{DOCKERFILE}: EXPOSE {sorted(exposed)} but config/seeq.toml listens on {sorted(want_ports)}")
    if entrypoint != ["seeq"]:
        fail(f"{DOCKERFILE}: ENTRYPOINT is {entrypoint}, expected [\"seeq\"]")
    if cmd != ["serve", "--config", "/etc/seeq/seeq.toml"]:
        fail(f"{DOCKERFILE}: CMD is {cmd}, expected [\"serve\", \"--config\", \"/etc/seeq/seeq.toml\"]")


def config_ports():
    text = open(os.path.join(ROOT, "config/seeq.toml"), encoding="utf-8").read()
    ports = set()
    for key in ("grpc_addr", "metrics_addr"):
        m = re.search(rf'^{key}\s*=\s*"[^"]*:(\d+)"', text, re.M)
        if not m:
            fail(f"config/seeq.toml: no {key} with a port")
        else:
            ports.add(m.group(1))
    return ports


# ------------------------------------------------------------------------------------------------- compose.yaml
COMPOSE_TOP = {"version", "name", "services", "networks", "volumes", "configs", "secrets", "include", "models"}


def load_yaml(rel):
    path = os.path.join(ROOT, rel)
    if not os.path.isfile(path):
        fail(f"{rel} is missing")
        return None
    text = open(path, encoding="utf-8").read()
    if "\t" in text:
        fail(f"{rel}: contains a tab (YAML indentation must be spaces)")
    if yaml is None:
        return text
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        fail(f"{rel}: not valid YAML: {e}")
        return None


def check_compose_structured(doc):
    if not isinstance(doc, dict):
        fail(f"{COMPOSE}: top level is not a mapping")
        return
    for key in doc:
        if key not in COMPOSE_TOP and not str(key).startswith("x-"):
            fail(f"{COMPOSE}: unknown top-level key {key!r}")
    services = doc.get("services")
    if not isinstance(services, dict):
        fail(f"{COMPOSE}: no services mapping")
        return
    for name in ("seeq", "prometheus"):
        if not isinstance(services.get(name), dict):
            fail(f"{COMPOSE}: no service {name!r}")
    declared = set((doc.get("volumes") or {}).keys())
    here = os.path.dirname(os.path.join(ROOT, COMPOSE))
    for name, svc in services.items():
        if not isinstance(svc, dict):
            continue
        if "image" not in svc and "build" not in svc:
            fail(f"{COMPOSE}: service {name!r} has neither image nor build")
        build = svc.get("build")
        if build is not None:
            ctx = build if isinstance(build, str) else build.get("context", ".")
            dockerfile = "Dockerfile" if isinstance(build, str) else build.get("dockerfile", "Dockerfile")
            ctx_path = os.path.normpath(os.path.join(here, ctx))
            if not os.path.isdir(ctx_path):
                fail(f"{COMPOSE}: service {name!r} build context {ctx!r} does not exist")
            elif not os.path.isfile(os.path.join(ctx_path, dockerfile)):
                fail(f"{COMPOSE}: service {name!r} dockerfile {dockerfile!r} not found in context {ctx!r}")
            elif os.path.normpath(os.path.join(ctx_path, dockerfile)) != os.path.join(ROOT, DOCKERFILE):
                fail(f"{COMPOSE}: service {name!r} does not build {DOCKERFILE}")
        for vol in svc.get("volumes") or []:
            source = vol.get("source") if isinstance(vol, dict) else str(vol).split(":")[0]
            if ":" not in str(vol) and not isinstance(vol, dict):
                continue  # anonymous volume
            if source and (source.startswith(".") or source.startswith("/")):
                if source.startswith(".") and not os.path.exists(os.path.normpath(os.path.join(here, source))):
                    fail(f"{COMPOSE}: service {name!r} mounts {source!r}, which does not exist")
            elif source and source not in declared:
                fail(f"{COMPOSE}: service {name!r} uses volume {source!r}, not declared under top-level volumes")
    seeq = services.get("seeq") or {}
    if not isinstance(seeq.get("build"), (dict, str)):
        fail(f"{COMPOSE}: service seeq is not built from the Dockerfile")
    ports = {str(p).split(":")[-1].split("/")[0] for p in seeq.get("ports") or []}
    for port in config_ports():
        if port not in ports:
            fail(f"{COMPOSE}: service seeq does not publish port {port}")
    prom = services.get("prometheus") or {}
    if not str(prom.get("image", "")).startswith("prom/prometheus:"):
        fail(f"{COMPOSE}: service prometheus does not use a pinned prom/prometheus image")
    if "9090" not in {str(p).split(":")[-1] for p in prom.get("ports") or []}:
        fail(f"{COMPOSE}: service prometheus does not publish port 9090")
    if not any(str(v).startswith("./prometheus.yml:") for v in prom.get("volumes") or []):
        fail(f"{COMPOSE}: service prometheus does not mount ./prometheus.yml")


def check_compose_text(text):
    """Without PyYAML: top-level keys, and the two services as direct children of services."""
    top = re.findall(r"^([A-Za-z0-9_.-]+):", text, re.M)
    for key in top:
        if key not in COMPOSE_TOP and not key.startswith("x-"):
            fail(f"{COMPOSE}: unknown top-level key {key!r}")
    if "services" not in top:
        fail(f"{COMPOSE}: no top-level services")
    for name in ("seeq", "prometheus"):
        if not re.search(rf"^  {name}:\s*$", text, re.M):
            fail(f"{COMPOSE}: no service {name!r}")
    for line in text.splitlines():
        if line.strip() and not line.lstrip().startswith("#") and (len(line) - len(line.lstrip())) % 2:
            fail(f"{COMPOSE}: odd indentation: {line!r}")
            break
    for needed in ("dockerfile: docker/Dockerfile", "50051:50051", "9464:9464", "9090:9090",
                   "./prometheus.yml:/etc/prometheus/prometheus.yml"):
        if needed not in text:
            fail(f"{COMPOSE}: expected {needed!r}")


def check_prometheus_structured(doc):
    if not isinstance(doc, dict):
        fail(f"{PROMETHEUS}: top level is not a mapping")
        return
    jobs = [j for j in doc.get("scrape_configs") or [] if isinstance(j, dict)]
    for job in jobs:
        targets = [t for sc in job.get("static_configs") or [] for t in sc.get("targets") or []]
        interval = job.get("scrape_interval", (doc.get("global") or {}).get("scrape_interval"))
        if "seeq:9464" in targets:
            if job.get("metrics_path", "/metrics") != "/metrics":
                fail(f"{PROMETHEUS}: job {job.get('job_name')!r} scrapes {job.get('metrics_path')!r}, not /metrics")
            if interval != "5s":
                fail(f"{PROMETHEUS}: job {job.get('job_name')!r} scrapes every {interval!r}, not 5s")
            return
    fail(f"{PROMETHEUS}: no scrape job targets seeq:9464")


def main():
    check_dockerfile()
    compose = load_yaml(COMPOSE)
    prometheus = load_yaml(PROMETHEUS)
    if yaml is None:
        print("docker/check: note: python3 has no PyYAML; YAML files get a line-based structural check only")
        if compose is not None:
            check_compose_text(compose)
        if prometheus is not None and not re.search(r"targets:.*seeq:9464", prometheus):
            fail(f"{PROMETHEUS}: no scrape target seeq:9464")
    else:
        if compose is not None:
            check_compose_structured(compose)
        if prometheus is not None:
            check_prometheus_structured(prometheus)
    if failures:
        print(f"docker/check: {len(failures)} finding(s)")
        sys.exit(1)
    print(f"docker/check: ok ({DOCKERFILE}, {COMPOSE}, {PROMETHEUS}; YAML {'parsed with PyYAML' if yaml else 'line-checked'})")


main()
PY
