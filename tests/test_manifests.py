"""The deployment files (deploy/k8s, docker-compose.yml, Prometheus, Grafana) against
the real CLI.

* every kustomize overlay renders (`kubectl kustomize`) and passes
  `kubernetes-validate --strict -k 1.30` (CRDs such as the ServiceMonitor are
  left out explicitly and checked by hand);
* the manifests agree with each other and with the image (ports, probes,
  replicas = barrier size, user id, checkpoint volume, entrypoint);
* every RLPS_* variable and every flag they set is a real flag of that
  subcommand;
* a server and its workers started on loopback with EXACTLY the command, args
  and env of the rendered manifests (and of docker-compose.yml) complete
  training rounds; only host names, ports and the checkpoint path are replaced.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import LISTENING, METRICS_ON, held_port, wait_for_line

REPO = Path(__file__).resolve().parents[1]
K8S = REPO / "deploy" / "k8s"
OVERLAYS = ["dev", "prod"]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "deploy" / "Dockerfile"
PROMETHEUS_YML = REPO / "deploy" / "prometheus" / "prometheus.yml"
DASHBOARD = REPO / "deploy" / "grafana" / "dashboards" / "rlps.json"
GRAFANA_DS = REPO / "deploy" / "grafana" / "provisioning" / "datasources" / "prometheus.yml"
GRAFANA_PROVIDERS = REPO / "deploy" / "grafana" / "provisioning" / "dashboards" / "rlps.yml"
CRD_GROUPS = ("monitoring.coreos.com/",)  # kinds validated by hand, not by kubernetes-validate
RLPS = Path(sys.executable).with_name("rlps")

# --------------------------------------------------------------------------- helpers


def kustomize(target: str) -> list[dict]:
    if shutil.which("kubectl") is None:
        pytest.skip("kubectl is not installed")
    r = subprocess.run(["kubectl", "kustomize", str(K8S / target)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return [d for d in yaml.safe_load_all(r.stdout) if d]


def find(docs: list[dict], kind: str, name: str | None = None) -> dict:
    hits = [d for d in docs if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert len(hits) == 1, f"expected one {kind} {name or ''}, found {len(hits)}"
    return hits[0]


def container(workload: dict) -> dict:
    cs = workload["spec"]["template"]["spec"]["containers"]
    assert len(cs) == 1
    return cs[0]


def configmap_data(docs: list[dict]) -> dict[str, dict[str, str]]:
    return {d["metadata"]["name"]: d.get("data", {}) for d in docs if d["kind"] == "ConfigMap"}


def k8s_env(docs: list[dict], workload: dict, pod_name: str) -> dict[str, str]:
    """The container's environment exactly as the kubelet would set it."""
    cms = configmap_data(docs)
    c = container(workload)
    env: dict[str, str] = {}
    for src in c.get("envFrom", []):
        env.update(cms[src["configMapRef"]["name"]])
    for e in c.get("env", []):
        if "value" in e:
            env[e["name"]] = str(e["value"])
            continue
        vf = e["valueFrom"]
        if "configMapKeyRef" in vf:
            ref = vf["configMapKeyRef"]
            assert ref["name"] in cms, f"{e['name']}: ConfigMap {ref['name']} is not in the rendering"
            assert ref["key"] in cms[ref["name"]], f"{e['name']}: key {ref['key']} missing"
            env[e["name"]] = cms[ref["name"]][ref["key"]]
        elif vf.get("fieldRef", {}).get("fieldPath") == "metadata.name":
            env[e["name"]] = pod_name
        else:
            raise AssertionError(f"unhandled valueFrom {vf}")
    return env


def dockerfile_stages() -> tuple[dict[str, dict], list[str]]:
    """The stages of deploy/Dockerfile: base (FROM), stages copied from (COPY --from) and
    ENTRYPOINT, CMD, USER, EXPOSE, HEALTHCHECK, in file order."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    stages: dict[str, dict] = {}
    order: list[str] = []
    cur: dict | None = None
    for line in text.splitlines():
        word, _, rest = line.strip().partition(" ")
        if word == "FROM":
            parts = rest.split()
            name = parts[2] if len(parts) == 3 and parts[1].upper() == "AS" else f"stage{len(order)}"
            cur = stages[name] = {"from": parts[0], "copy_from": [], "config": {}}
            order.append(name)
        elif cur is None:
            continue
        elif word == "COPY" and (m := re.search(r"--from=(\S+)", rest)):
            cur["copy_from"].append(m.group(1))
        elif word in ("ENTRYPOINT", "CMD"):
            cur["config"][word] = json.loads(rest)
        elif word == "USER":
            cur["config"]["USER"] = rest.strip()
        elif word == "EXPOSE":
            cur["config"]["EXPOSE"] = [int(p) for p in rest.split()]
        elif word == "HEALTHCHECK":
            cur["config"]["HEALTHCHECK"] = rest.strip()
    return stages, order


def dockerfile_runtime(target: str | None = None) -> dict[str, object]:
    """ENTRYPOINT, CMD, USER, EXPOSE and HEALTHCHECK of a target of deploy/Dockerfile (default:
    the last stage, what `docker build` without --target makes), inherited along FROM."""
    stages, order = dockerfile_stages()
    name = target or order[-1]
    assert name in stages, f"deploy/Dockerfile has no stage {name}"
    chain = []
    while name in stages:
        chain.append(name)
        name = stages[name]["from"]
    out: dict[str, object] = {}
    for n in reversed(chain):
        out.update(stages[n]["config"])
    return out


def dockerfile_closure(target: str) -> set[str]:
    """Every stage whose files can end up in `target` (its FROM chain and COPY --from, transitively)."""
    stages, _ = dockerfile_stages()
    seen: set[str] = set()
    todo = [target]
    while todo:
        n = todo.pop()
        if n in seen or n not in stages:
            continue
        seen.add(n)
        todo += [stages[n]["from"], *stages[n]["copy_from"]]
    return seen


def image_repo(image: str) -> str:
    """registry.example.com/rlps-server:0.1.0 -> rlps-server"""
    return image.rsplit("/", 1)[-1].split("@")[0].split(":")[0]


def cli_flags(sub: str) -> set[str]:
    """Every option string of `rlps <sub>`, from the real argument parser."""

    from rlps.cli import build_parser, command_actions

    parser, _ = build_parser([sub], sub)
    return {o for a in command_actions(parser, sub) for o in a.option_strings if o.startswith("--")}


def env_name(flag: str) -> str:
    return "RLPS_" + flag[2:].replace("-", "_").upper()


def compose_interpolate(text: str, env: dict[str, str]) -> str:
    """docker-compose's ${VAR}, ${VAR:-default}, ${VAR-default} substitution."""

    def sub(m: re.Match) -> str:
        name, op, default = m.group(1), m.group(2), m.group(3) or ""
        val = env.get(name)
        if op == ":-":
            return val if val else default
        if op == "-":
            return default if val is None else val
        return val or ""

    return re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:-|-)([^}]*))?\}", sub, text)


def _interpolate_tree(node, env: dict[str, str]):
    if isinstance(node, str):
        return compose_interpolate(node, env)
    if isinstance(node, list):
        return [_interpolate_tree(x, env) for x in node]
    if isinstance(node, dict):
        return {k: _interpolate_tree(v, env) for k, v in node.items()}
    return node


def compose_services(env: dict[str, str] | None = None) -> dict:
    """docker-compose.yml as docker-compose reads it with only `env` set (defaults otherwise):
    parsed first, then ${...} substituted in the string values."""
    doc = _interpolate_tree(yaml.safe_load(COMPOSE.read_text()), env or {})
    return doc["services"]


def compose_env(svc: dict) -> dict[str, str]:
    env = svc.get("environment", {})
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


# --------------------------------------------------------------------------- kustomize


@pytest.mark.parametrize("target", ["base", "overlays/dev", "overlays/prod"])
def test_overlay_renders(target):
    docs = kustomize(target)
    kinds = sorted({d["kind"] for d in docs})
    for kind in ["Namespace", "ConfigMap", "StatefulSet", "Deployment", "Service"]:
        assert kind in kinds, f"{target}: no {kind} in {kinds}"
    ns = find(docs, "Namespace")["metadata"]["name"]
    for d in docs:
        if d["kind"] != "Namespace":
            assert d["metadata"].get("namespace") == ns, f"{d['kind']}/{d['metadata']['name']} outside {ns}"


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_kubernetes_validate_strict(overlay, tmp_path):
    exe = shutil.which("kubernetes-validate") or str(Path(sys.executable).with_name("kubernetes-validate"))
    if not Path(exe).exists():
        pytest.skip("kubernetes-validate is not installed (pip install kubernetes-validate)")
    docs = kustomize(f"overlays/{overlay}")
    core = [d for d in docs if not d["apiVersion"].startswith(CRD_GROUPS)]
    crds = [f"{d['kind']}/{d['metadata']['name']}" for d in docs if d["apiVersion"].startswith(CRD_GROUPS)]
    print(f"{overlay}: validating {len(core)} resources; CRDs left out: {crds or 'none'}")
    f = tmp_path / f"{overlay}.yaml"
    f.write_text(yaml.safe_dump_all(core))
    r = subprocess.run([exe, "--strict", "-k", "1.30", str(f)], capture_output=True, text=True, timeout=120)
    print(r.stdout[-3000:], r.stderr[-3000:])
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("passed") == len(core), r.stdout
    if overlay == "prod":
        assert crds == ["ServiceMonitor/rlps"]


def test_prod_servicemonitor_selects_server_and_workers():
    docs = kustomize("overlays/prod")
    sm = find(docs, "ServiceMonitor")
    assert sm["apiVersion"] == "monitoring.coreos.com/v1"
    assert sm["metadata"]["namespace"] == find(docs, "Namespace")["metadata"]["name"]
    expr = sm["spec"]["selector"]["matchExpressions"]
    assert len(expr) == 1 and expr[0]["operator"] == "In"
    wanted = set(expr[0]["values"])
    ports = {e["port"] for e in sm["spec"]["endpoints"]}
    selected = [s for s in docs if s["kind"] == "Service"
                and s["metadata"].get("labels", {}).get(expr[0]["key"]) in wanted]
    names = {s["metadata"]["labels"][expr[0]["key"]] for s in selected}
    assert names == {"rlps-server", "rlps-worker"}, names
    for s in selected:
        assert ports <= {p["name"] for p in s["spec"]["ports"]}, s["metadata"]["name"]
    # every selected Service's selector finds the pods of a workload
    pods = {container(w)["name"]: w["spec"]["template"]["metadata"]["labels"]
            for w in docs if w["kind"] in ("StatefulSet", "Deployment")}
    for s in selected:
        assert any(s["spec"]["selector"].items() <= labels.items() for labels in pods.values())


@pytest.mark.parametrize("target", ["base", "overlays/dev", "overlays/prod"])
def test_manifests_agree_with_each_other_and_the_image(target):
    docs = kustomize(target)
    image = dockerfile_runtime("server")
    server = find(docs, "StatefulSet", "rlps-server")
    workers = find(docs, "Deployment", "rlps-worker")
    srv, wrk = container(server), container(workers)
    senv = k8s_env(docs, server, "rlps-server-0")
    wenv = k8s_env(docs, workers, "rlps-worker-x")

    # one image per role: the server runs the server image, the workers the worker image
    assert image_repo(srv["image"]) == "rlps-server", srv["image"]
    assert image_repo(wrk["image"]) == "rlps-worker", wrk["image"]
    assert dockerfile_runtime("server")["CMD"] == ["server"] and dockerfile_runtime("worker")["CMD"] == ["worker"]
    # the image's entrypoint runs: no command override, args start with the role
    assert image["ENTRYPOINT"] == dockerfile_runtime("worker")["ENTRYPOINT"] == ["rlps"]
    assert "command" not in srv and "command" not in wrk
    assert srv["args"][0] == "server" and wrk["args"][0] == "worker"
    # one server; the barrier size is the number of worker replicas
    assert server["spec"]["replicas"] == 1
    assert int(senv["RLPS_WORKERS"]) == workers["spec"]["replicas"], "RLPS_WORKERS != worker replicas"
    assert int(senv["RLPS_MIN_WORKERS"]) <= workers["spec"]["replicas"]
    # ports, probes, services
    grpc_port = int(senv["RLPS_PORT"])
    ports = {p["name"]: p["containerPort"] for p in srv["ports"]}
    assert ports == {"grpc": grpc_port, "session": int(senv["RLPS_SESSION_PORT"]),
                     "metrics": int(senv["RLPS_METRICS_PORT"])}
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert srv[probe]["grpc"]["port"] == grpc_port, probe
    assert set(image["EXPOSE"]) >= set(ports.values())
    svcs = {s["metadata"]["name"]: s for s in docs if s["kind"] == "Service"}
    assert svcs["rlps-server-headless"]["spec"]["clusterIP"] == "None"
    assert server["spec"]["serviceName"] == "rlps-server-headless"
    assert svcs["rlps-server"]["spec"].get("type", "ClusterIP") == "ClusterIP"
    for name in ("rlps-server", "rlps-server-headless"):
        sp = {p["name"]: p for p in svcs[name]["spec"]["ports"]}
        assert sp["grpc"]["port"] == grpc_port and sp["grpc"]["targetPort"] == "grpc"
        assert sp["metrics"]["targetPort"] == "metrics"
        # the session port the server offers at Join is the one the Service forwards
        assert sp["session"]["port"] == ports["session"] and sp["session"]["targetPort"] == "session"
    host, _, port = wenv["RLPS_SERVER"].rpartition(":")
    assert host == "rlps-server" and int(port) == sp["grpc"]["port"], wenv["RLPS_SERVER"]
    # Prometheus annotations point at the metrics ports
    for w, env in ((server, senv), (workers, wenv)):
        ann = w["spec"]["template"]["metadata"]["annotations"]
        assert ann["prometheus.io/scrape"] == "true"
        assert int(ann["prometheus.io/port"]) == int(env["RLPS_METRICS_PORT"])
        assert {p["name"]: p["containerPort"] for p in container(w)["ports"]}["metrics"] == int(ann["prometheus.io/port"])
    assert wrk["livenessProbe"]["httpGet"]["port"] == "metrics"
    # checkpoints on the PVC of the volumeClaimTemplate, resumed after a restart
    claim = server["spec"]["volumeClaimTemplates"][0]["metadata"]["name"]
    mounts = {m["name"]: m["mountPath"] for m in srv["volumeMounts"]}
    args = srv["args"]
    assert args[args.index("--checkpoint-dir") + 1] == mounts[claim]
    assert "--resume" in args
    # non-root, as the image's USER; resources everywhere
    uid = int(str(image["USER"]).split(":")[0])
    assert dockerfile_runtime("worker")["USER"] == image["USER"]
    for w in (server, workers):
        sc = w["spec"]["template"]["spec"]["securityContext"]
        assert sc["runAsNonRoot"] is True and sc["runAsUser"] == uid
        c = container(w)
        assert c["securityContext"]["allowPrivilegeEscalation"] is False
        assert {"requests", "limits"} <= c["resources"].keys()
    assert server["spec"]["template"]["spec"]["securityContext"]["fsGroup"] == uid
    if target == "overlays/dev":
        assert srv["imagePullPolicy"] == wrk["imagePullPolicy"] == "IfNotPresent"
    if target == "overlays/prod":
        anti = workers["spec"]["template"]["spec"]["affinity"]["podAntiAffinity"]
        terms = anti["preferredDuringSchedulingIgnoredDuringExecution"]
        assert any(t["podAffinityTerm"]["labelSelector"]["matchLabels"] == {"app.kubernetes.io/name": "rlps-worker"}
                   for t in terms)


def test_overlays_differ_from_base_only_in_settings_and_resources():
    """dev and prod run the same command lines and variables as base; only values differ."""
    base = kustomize("base")
    for overlay in OVERLAYS:
        docs = kustomize(f"overlays/{overlay}")
        for kind, name in (("StatefulSet", "rlps-server"), ("Deployment", "rlps-worker")):
            b, o = container(find(base, kind, name)), container(find(docs, kind, name))
            assert o["args"] == b["args"], (overlay, name)
            assert [e["name"] for e in o["env"]] == [e["name"] for e in b["env"]], (overlay, name)


def test_env_and_flags_are_real_cli_flags():
    """Every RLPS_* variable and --flag in the manifests names a flag of that subcommand."""
    flags = {sub: cli_flags(sub) for sub in ("server", "worker")}
    checked = 0
    sources = []
    for target in ["base", *[f"overlays/{o}" for o in OVERLAYS]]:
        docs = kustomize(target)
        for w in (find(docs, "StatefulSet", "rlps-server"), find(docs, "Deployment", "rlps-worker")):
            c = container(w)
            sources.append((f"{target}:{w['metadata']['name']}", c["args"], k8s_env(docs, w, "pod-0")))
    for name, svc in compose_services().items():
        cmd = svc.get("command")
        if cmd and cmd[0] in flags:
            sources.append((f"compose:{name}", cmd, compose_env(svc)))
    for where, args, env in sources:
        sub = args[0]
        for a in args[1:]:
            if a.startswith("--"):
                assert a.split("=")[0] in flags[sub], f"{where}: {a} is not a flag of rlps {sub}"
                checked += 1
        for var in env:
            if var.startswith("RLPS_"):
                assert var in {env_name(f) for f in flags[sub]}, f"{where}: {var} is not a flag of rlps {sub}"
                checked += 1
    assert checked > 20


# --------------------------------------------------------------------------- the images


def test_dockerfile_has_one_image_per_role():
    """server: the core dependencies only; worker: the same layers plus the worker extra."""
    stages, order = dockerfile_stages()
    assert {"server", "worker"} <= stages.keys()
    assert order[-1] == "server", "`docker build` without --target should give the lean server image"
    # nothing of the worker extra reaches the server image
    assert "worker-deps" not in dockerfile_closure("server")
    assert "worker-deps" in dockerfile_closure("worker")
    # both on the same runtime stage: the base and the core dependencies are shared layers
    assert stages["server"]["from"] == stages["worker"]["from"]
    text = DOCKERFILE.read_text()
    assert "requirements.py /tmp/pyproject.toml --only worker" in text
    assert "requirements.py /tmp/pyproject.toml >" in text  # the core, no extra
    for role in ("server", "worker"):
        rt = dockerfile_runtime(role)
        assert rt["ENTRYPOINT"] == ["rlps"] and rt["CMD"] == [role]
        assert str(rt["USER"]).split(":")[0] not in ("", "0", "root")
        assert set(rt["EXPOSE"]) >= {50051, 9100}


def test_compose_health_checks_are_the_images():
    """compose runs the image's own check (deploy/healthcheck.py), only more often."""
    hc = str(dockerfile_runtime("server")["HEALTHCHECK"])
    image_cmd = json.loads(hc[hc.index("CMD ") + 4:])
    assert image_cmd[-1] == "/opt/rlps/bin/rlps-healthcheck"
    assert "COPY deploy/healthcheck.py /opt/rlps/bin/rlps-healthcheck" in DOCKERFILE.read_text()
    services = compose_services()
    for name in ("parameter-server", "worker"):
        assert services[name]["healthcheck"]["test"] == ["CMD", *image_cmd], name


# --------------------------------------------------------------------------- compose


def test_compose_file():
    services = compose_services()
    assert {"parameter-server", "worker", "prometheus", "grafana"} <= services.keys()
    server, worker = services["parameter-server"], services["worker"]
    senv, wenv = compose_env(server), compose_env(worker)
    # defaults: CartPole-v1, l-weighted, 3 workers
    assert wenv["RLPS_ENV"] == "CartPole-v1"
    assert senv["RLPS_AGGREGATOR"] == "l-weighted"
    assert senv["RLPS_WORKERS"] == "3" and int(worker["deploy"]["replicas"]) == 3
    # variables set the settings
    over = compose_services({"RLPS_WORKERS": "5", "RLPS_ENV": "LunarLander-v3", "RLPS_AGGREGATOR": "r-weighted"})
    assert compose_env(over["parameter-server"])["RLPS_WORKERS"] == "5"
    assert int(over["worker"]["deploy"]["replicas"]) == 5
    assert compose_env(over["worker"])["RLPS_ENV"] == "LunarLander-v3"
    assert compose_env(over["parameter-server"])["RLPS_AGGREGATOR"] == "r-weighted"
    assert senv["RLPS_MODE"] == "sync" and wenv["RLPS_ALGO"] == "ppo"  # the paper's synchronous PPO
    over = compose_services({"RLPS_MODE": "async", "RLPS_ALGO": "impala", "RLPS_LR": "1e-3"})
    assert compose_env(over["parameter-server"])["RLPS_MODE"] == "async"
    assert compose_env(over["parameter-server"])["RLPS_LR"] == "1e-3"
    assert compose_env(over["worker"])["RLPS_ALGO"] == "impala"
    # workers scale: no fixed name, no host ports, restarted by the engine
    assert "container_name" not in worker and "ports" not in worker
    assert worker["restart"] in ("unless-stopped", "on-failure", "always")
    assert worker["depends_on"]["parameter-server"]["condition"] == "service_healthy"
    # the server keeps checkpoints on a named volume and resumes from them
    cmd = server["command"]
    ckpt = cmd[cmd.index("--checkpoint-dir") + 1]
    assert "--resume" in cmd
    vols = {v.split(":")[1]: v.split(":")[0] for v in server["volumes"]}
    assert vols[ckpt] in (yaml.safe_load(COMPOSE.read_text())["volumes"] or {})
    assert "healthcheck" in server
    host, _, port = wenv["RLPS_SERVER"].rpartition(":")
    assert host == "parameter-server" and port == senv["RLPS_PORT"]
    # monitoring is opt-in (its images are pulled from a registry)
    for name in ("prometheus", "grafana"):
        assert services[name]["profiles"] == ["monitoring"]
    assert {"parameter-server", "worker"} & {n for n, s in services.items() if s.get("profiles")} == set()
    # the image's entrypoint runs: command is the role
    assert "entrypoint" not in server and "entrypoint" not in worker
    assert cmd[0] == "server" and worker["command"][0] == "worker"
    # one image per role, each built from its target of deploy/Dockerfile
    for svc, role in ((server, "server"), (worker, "worker")):
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile" and svc["build"]["target"] == role
        assert image_repo(svc["image"]) == f"rlps-{role}", svc["image"]
        assert dockerfile_runtime(role)["CMD"] == [role]
    over = compose_services({"RLPS_SERVER_IMAGE": "reg/s:1", "RLPS_WORKER_IMAGE": "reg/w:1"})
    assert over["parameter-server"]["image"] == "reg/s:1" and over["worker"]["image"] == "reg/w:1"


def test_docker_compose_config_validates():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package docker-compose) is not installed")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RLPS_", "COMPOSE_"))}
    r = subprocess.run([exe, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([exe, "-f", str(COMPOSE), "--profile", "monitoring", "config"], capture_output=True, text=True,
                       env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    rendered = yaml.safe_load(r.stdout)["services"]
    mine = compose_services()
    for name in ("parameter-server", "worker"):
        assert rendered[name]["command"] == mine[name]["command"]
        assert {k: str(v) for k, v in rendered[name]["environment"].items()} == compose_env(mine[name])


# --------------------------------------------------------------------------- Prometheus and Grafana


def test_prometheus_config_scrapes_server_and_every_worker():
    cfg = yaml.safe_load(PROMETHEUS_YML.read_text())
    services = compose_services()
    jobs = {j["job_name"]: j for j in cfg["scrape_configs"]}
    server_metrics = compose_env(services["parameter-server"])["RLPS_METRICS_PORT"]
    worker_metrics = compose_env(services["worker"])["RLPS_METRICS_PORT"]
    assert jobs["rlps-server"]["static_configs"][0]["targets"] == [f"parameter-server:{server_metrics}"]
    dns = jobs["rlps-worker"]["dns_sd_configs"][0]
    assert dns["names"] == ["worker"] and dns["type"] == "A" and str(dns["port"]) == worker_metrics
    promtool = shutil.which("promtool")
    if promtool:
        r = subprocess.run([promtool, "check", "config", str(PROMETHEUS_YML)], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
    else:
        print("promtool not installed (Debian package prometheus): syntax not checked")


REQUIRED_METRICS = ["rlps_barrier_wait_seconds", "rlps_stragglers_dropped_total", "rlps_rounds_total",
                    "rlps_workers_active", "rlps_worker_reward", "rlps_aggregation_weight",
                    "rlps_push_bytes_total", "rlps_pull_bytes_total"]


def dashboard_exprs() -> list[str]:
    dash = json.loads(DASHBOARD.read_text())
    return [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]


def test_grafana_dashboard_and_provisioning(tmp_path):
    dash = json.loads(DASHBOARD.read_text())
    exprs = dashboard_exprs()
    text = " ".join(exprs)
    for metric in REQUIRED_METRICS:
        assert metric in text, f"dashboard shows no {metric}"
    assert "histogram_quantile(0.5," in text and "histogram_quantile(0.99," in text
    assert "rate(rlps_rounds_total" in text
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    # the data source the panels use is the provisioned one
    ds = yaml.safe_load(GRAFANA_DS.read_text())["datasources"]
    assert [d["type"] for d in ds] == ["prometheus"]
    assert dash["templating"]["list"][0]["current"]["value"] == ds[0]["uid"]
    assert ds[0]["url"] == "http://prometheus:9090"
    # the provider path is where docker-compose mounts deploy/grafana/dashboards
    path = yaml.safe_load(GRAFANA_PROVIDERS.read_text())["providers"][0]["options"]["path"]
    mounts = compose_services()["grafana"]["volumes"]
    assert f"./deploy/grafana/dashboards:{path}:ro" in mounts
    assert "./deploy/grafana/provisioning:/etc/grafana/provisioning:ro" in mounts
    # every query is valid PromQL (promtool parses it as a recording rule)
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not installed (Debian package prometheus): PromQL not parsed")
    rules = {"groups": [{"name": "dashboard", "rules": [
        {"record": f"rlps:dashboard_{i}", "expr": e.replace("$__rate_interval", "1m")}
        for i, e in enumerate(exprs)]}]}
    f = tmp_path / "rules.yml"
    f.write_text(yaml.safe_dump(rules))
    r = subprocess.run([promtool, "check", "rules", str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


# --------------------------------------------------------------------------- run what the manifests say


class Cluster:
    """Processes started from (argv, env) pairs; stopped and reaped at the end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen:
        base = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
        log = self.tmp / f"{name}.log"
        print(f"start {name}: {' '.join(argv)}\n   env {json.dumps(env, sort_keys=True)}")
        p = subprocess.Popen(argv, env={**base, **env}, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                             cwd=self.tmp, start_new_session=True)
        self.procs.append((name, p, log))
        return p

    def stop(self) -> None:
        for _, p, _ in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 15
        for name, p, log in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def logs(self) -> str:
        return "\n".join(f"--- {n} (rc={p.poll()})\n" + log.read_text(errors="replace")[-2000:]
                         for n, p, log in self.procs)


def entry(cmd: list[str]) -> list[str]:
    """The image runs ENTRYPOINT + args; here `rlps` is this virtualenv's entry point."""
    image = dockerfile_runtime(cmd[0] if cmd and cmd[0] in ("server", "worker") else None)
    argv = list(image["ENTRYPOINT"]) + list(cmd)
    assert argv[0] == "rlps"
    return [str(RLPS), *argv[1:]]


def wait_rounds(addr: str, cluster: Cluster, rounds: int, workers: int, timeout: float,
                token: str | None = None) -> object:
    from rlps import ParameterServerClient

    deadline = time.monotonic() + timeout
    st = None
    with ParameterServerClient(addr, timeout=5, retries=1, token=token) as c:
        while time.monotonic() < deadline:
            for name, p, _ in cluster.procs:
                assert p.poll() is None, f"{name} exited with {p.returncode}\n{cluster.logs()}"
            try:
                st = c.status()
            except Exception:  # noqa: BLE001 - server still starting
                st = None
            if st is not None and st.rounds_completed >= rounds and len(st.workers) >= workers:
                return st
            time.sleep(0.5)
    raise AssertionError(f"no {rounds} rounds with {workers} workers in {timeout} s: {st}\n{cluster.logs()}")


def run_and_check(tmp_path: Path, server_cmd, server_env, worker_cmd, worker_envs, ckpt_dir: str):
    """Starts the server and workers as given (only ports, hosts and the checkpoint path replaced);
    returns the server's status after 2 rounds.

    Ports: the server's gRPC binds port 0 and each worker's /metrics any free port (-1); both
    print the port they got. The server's /metrics cannot be asked for any port (0 is "off"):
    its port is held (conftest.held_port) until the server listens on it."""
    ckpt = tmp_path / "checkpoints"
    ckpt.mkdir()
    server_cmd = [a.replace(ckpt_dir, str(ckpt)) for a in server_cmd]
    cluster = Cluster(tmp_path)
    try:
        with held_port() as metrics_port:
            server_env = {**server_env, "RLPS_PORT": "0", "RLPS_METRICS_PORT": str(metrics_port),
                          "RLPS_HOST": "127.0.0.1"}
            proc = cluster.start("server", entry(server_cmd), server_env)
            started = wait_for_line(tmp_path / "server.log", LISTENING + ", " + METRICS_ON, proc)
        grpc_port = int(started.group(1))
        assert int(started.group(2)) == metrics_port
        workers = []
        for i, env in enumerate(worker_envs):
            host = env["RLPS_SERVER"].rpartition(":")[0]
            assert host in ("rlps-server", "parameter-server")
            assert env["RLPS_METRICS_PORT"] not in ("", "0"), "the manifest's workers serve no /metrics"
            env = {**env, "RLPS_SERVER": f"127.0.0.1:{grpc_port}", "RLPS_METRICS_PORT": "-1"}
            workers.append(cluster.start(f"worker{i}", entry(worker_cmd), env))
        worker_metrics = [int(wait_for_line(tmp_path / f"worker{i}.log", METRICS_ON, p).group(1))
                          for i, p in enumerate(workers)]
        t0 = time.monotonic()
        st = wait_rounds(f"127.0.0.1:{grpc_port}", cluster, rounds=2, workers=len(worker_envs), timeout=240,
                         token=server_env.get("RLPS_TOKEN") or None)
        print(f"2 rounds with {len(worker_envs)} workers in {time.monotonic() - t0:.1f} s; status round {st.round}")
        assert st.settings.barrier_size == int(server_env["RLPS_WORKERS"])
        assert st.settings.aggregator == server_env["RLPS_AGGREGATOR"]
        assert st.active_workers == len(worker_envs)
        # the checkpoint and the round log went where the manifest says
        assert list(ckpt.glob("*.safetensors")), f"no checkpoint in {ckpt}: {list(ckpt.iterdir())}"
        assert (ckpt / "rounds.jsonl").exists()
        import urllib.request

        text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
        assert "rlps_rounds_total" in text
        for port in worker_metrics:  # every worker serves its own /metrics
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
            assert "rlps_worker_pushes_total" in text
        return st
    finally:
        cluster.stop()


@pytest.mark.timeout(420)
def test_k8s_manifests_run_as_written(tmp_path):
    """dev overlay: the StatefulSet's and the Deployment's container, as rendered."""
    docs = kustomize("overlays/dev")
    server = find(docs, "StatefulSet", "rlps-server")
    workers = find(docs, "Deployment", "rlps-worker")
    srv, wrk = container(server), container(workers)
    mounts = {m["name"]: m["mountPath"] for m in srv["volumeMounts"]}
    n = workers["spec"]["replicas"]
    run_and_check(tmp_path, srv.get("command", []) + srv["args"], k8s_env(docs, server, "rlps-server-0"),
                  wrk.get("command", []) + wrk["args"],
                  [k8s_env(docs, workers, f"rlps-worker-5d9f8-{i}") for i in range(n)],
                  ckpt_dir=mounts["checkpoints"])


@pytest.mark.timeout(420)
def test_compose_services_run_as_written(tmp_path):
    """docker-compose.yml with its defaults: parameter-server and worker x replicas."""
    services = compose_services()
    server, worker = services["parameter-server"], services["worker"]
    vols = {v.split(":")[1]: v.split(":")[0] for v in server["volumes"]}
    ckpt_dir = next(p for p in vols if p in server["command"])
    n = int(worker["deploy"]["replicas"])
    run_and_check(tmp_path, server["command"], compose_env(server), worker["command"],
                  # each container has its own hostname (RLPS_NAME={hostname})
                  [dict(compose_env(worker), HOSTNAME=f"c0ffee{i}") for i in range(n)], ckpt_dir=ckpt_dir)


@pytest.mark.timeout(420)
def test_compose_services_run_async_a3c_as_written(tmp_path):
    """docker-compose.yml with RLPS_MODE=async RLPS_ALGO=a3c: the server applies every push at
    once and the workers run A3C."""
    services = compose_services({"RLPS_MODE": "async", "RLPS_ALGO": "a3c", "RLPS_LR": "1e-3"})
    server, worker = services["parameter-server"], services["worker"]
    vols = {v.split(":")[1]: v.split(":")[0] for v in server["volumes"]}
    ckpt_dir = next(p for p in vols if p in server["command"])
    n = int(worker["deploy"]["replicas"])
    st = run_and_check(tmp_path, server["command"], compose_env(server), worker["command"],
                       [dict(compose_env(worker), HOSTNAME=f"c0ffee{i}") for i in range(n)], ckpt_dir=ckpt_dir)
    assert st.settings.mode == "async" and st.settings.learning_rate == pytest.approx(1e-3)
    assert "algo a3c, update" in (tmp_path / "worker0.log").read_text()  # the worker's start line
