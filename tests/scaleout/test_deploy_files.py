"""Static checks of the deployment files: Dockerfile, deploy/docker-compose.yml, deploy/nginx.conf and
deploy/k8s/*.yaml. No Docker engine or cluster runs here, so nothing is built or deployed: the files are
parsed and cross-checked against the code (Settings field names, routes, ports, image, user), and the
configuration they give is fed to ``Settings`` to show the service would accept it. ``nginx -t`` and
``kubectl kustomize`` run too when those binaries are installed.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from tests.scaleout.harness import REPO, render_nginx_conf

yaml = pytest.importorskip("yaml", reason="PyYAML parses the deployment files")

DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"
SETTINGS_ENV = {f"ACTIVEFACE_{name.upper()}" for name in Settings.model_fields}
IMAGE = "activeface:0.1.0"


# --- helpers ----------------------------------------------------------------------------------------------


def _routes() -> set[str]:
    # create_app only builds the routing table; models and stores load in the lifespan, not run here.
    # The OpenAPI paths, not app.routes: newer FastAPI keeps included routers as lazy entries there.
    return set(create_app(Settings()).openapi()["paths"])


def _dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""
    text = (REPO / "Dockerfile").read_text()
    logical = re.sub(
        r"\\\n", " ", "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    )
    return [(m[1].upper(), m[2].strip()) for m in re.finditer(r"^\s*(\w+)\s+(.*)$", logical, re.M)]


def _docker_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for instruction, args in _dockerfile():
        if instruction == "ENV":
            env.update(dict(re.findall(r"(\w+)=(\S+)", args)))
    return env


def _interpolate(text: str) -> str:
    """Compose-style ``${VAR}``, ``${VAR:-default}``, ``${VAR:?message}`` with test values; ``$$`` → ``$``."""

    def value(m: re.Match[str]) -> str:
        name, op, arg = m[1], m[2], m[3]
        if op == ":-":
            return arg
        return f"test-{name.lower().replace('_', '-')}"

    return re.sub(r"\$\{(\w+)(?:(:[-?])([^}]*))?\}", value, text).replace("$$", "$")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    loaded: dict[str, Any] = yaml.safe_load(_interpolate((DEPLOY / "docker-compose.yml").read_text()))
    return loaded


@pytest.fixture(scope="module")
def k8s() -> dict[str, dict[str, Any]]:
    """Every manifest under deploy/k8s, by kind (one object per kind here)."""
    docs: dict[str, dict[str, Any]] = {}
    for path in sorted(K8S.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                assert doc["kind"] not in docs, f"two {doc['kind']} objects; the checks below assume one"
                docs[doc["kind"]] = doc | {"__file__": path.name}
    return docs


@pytest.fixture(scope="module")
def routes() -> set[str]:
    return _routes()


@pytest.fixture
def keys_file(tmp_path: Path) -> Path:
    path = tmp_path / "api_keys"
    path.write_text(hash_key_line(key_id="ops", role="admin", key=generate_key()) + "\n")
    return path


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[pytest.MonkeyPatch]:
    import os

    for name in list(os.environ):
        if name.startswith("ACTIVEFACE_"):
            monkeypatch.delenv(name)
    yield monkeypatch


def _settings_from(env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> Settings:
    """Settings exactly as a container with this environment would read them."""
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return Settings()


# --- Dockerfile -------------------------------------------------------------------------------------------


def test_dockerfile_env_port_user_and_command(routes: set[str], k8s: dict[str, dict[str, Any]]) -> None:
    instructions = _dockerfile()
    env = _docker_env()
    assert {k for k in env if k.startswith("ACTIVEFACE_")} <= SETTINGS_ENV
    expose = [args for ins, args in instructions if ins == "EXPOSE"]
    assert expose == [env["ACTIVEFACE_PORT"]]
    # The HEALTHCHECK probes an existing, open route.
    health = next(args for ins, args in instructions if ins == "HEALTHCHECK")
    probed = re.findall(r"(/\w+)'", health)
    assert probed and set(probed) <= routes
    # A numeric USER, the one the Kubernetes securityContext names (runAsNonRoot can verify only numbers).
    user = next(args for ins, args in instructions if ins == "USER")
    assert re.fullmatch(r"\d+(:\d+)?", user)
    assert (
        int(user.split(":")[0])
        == k8s["Deployment"]["spec"]["template"]["spec"]["securityContext"]["runAsUser"]
    )
    # python -m service: JSON logs and readable configuration errors (not the bare uvicorn CLI).
    assert next(args for ins, args in instructions if ins == "CMD") == '["python", "-m", "service"]'


def test_dockerfile_installs_the_scale_backends() -> None:
    import tomllib

    runs = " ".join(args for ins, args in _dockerfile() if ins == "RUN")
    assert "pip install '.[scale]'" in runs  # psycopg + redis-py: compose and k8s use both backends
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("psycopg") for d in extras["scale"]) and any(
        d.startswith("redis") for d in extras["scale"]
    )
    for ins, args in _dockerfile():
        if ins == "COPY":
            *sources, _ = args.split()
            for source in sources:
                assert (REPO / source).exists(), f"COPY {source}: not in the repository"


def test_dockerfile_copies_every_package_pyproject_installs() -> None:
    # `pip install .` inside the image finds only what was copied: a package missing here installs a
    # wheel that fails at import time (as `common/` once did).
    import tomllib

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = {pattern.rstrip("*") for pattern in include["include"]}
    copied = {
        source.rstrip("/") for ins, args in _dockerfile() if ins == "COPY" for source in args.split()[:-1]
    }
    assert packages <= copied, f"not copied into the image: {sorted(packages - copied)}"


# --- docker compose ---------------------------------------------------------------------------------------


def test_compose_services_healthchecks_and_dependencies(compose: dict[str, Any], routes: set[str]) -> None:
    services = compose["services"]
    assert {"postgres", "redis", "api", "nginx"} <= set(services)
    for name, service in services.items():
        assert service.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"
        assert service.get("restart") == "unless-stopped", name
        for dependency, condition in service.get("depends_on", {}).items():
            assert dependency in services
            assert condition == {"condition": "service_healthy"}, (name, dependency)
    api = services["api"]
    assert api["image"] == IMAGE
    assert (
        api["build"]["context"] == ".."
        and (DEPLOY / api["build"]["context"] / api["build"]["dockerfile"]).is_file()
    )
    assert int(api["deploy"]["replicas"]) >= 2
    # The api healthcheck probes readiness; the route exists.
    probed = set(re.findall(r"http://127\.0\.0\.1:\d+(/\w+)", " ".join(api["healthcheck"]["test"])))
    assert probed and probed <= routes
    # Named volumes and secrets are declared, and the files they name exist (the key file is the operator's).
    for service in services.values():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (DEPLOY / source).is_file(), volume
            else:
                assert source in compose["volumes"], volume
        for secret in service.get("secrets", []):
            assert secret in compose["secrets"]


def test_compose_api_environment_is_accepted_by_settings(
    compose: dict[str, Any], keys_file: Path, clean_env: pytest.MonkeyPatch
) -> None:
    api = compose["services"]["api"]
    env = {k: str(v) for k, v in api["environment"].items()}
    assert {k for k in env if k.startswith("ACTIVEFACE_")} <= SETTINGS_ENV
    # The keys file is the compose secret's mount point.
    assert env["ACTIVEFACE_API_KEYS_FILE"] == f"/run/secrets/{api['secrets'][0]}"
    env["ACTIVEFACE_API_KEYS_FILE"] = str(keys_file)
    settings = _settings_from(env, clean_env)
    assert settings.environment == "production" and not settings.binds_loopback_only
    assert settings.gallery_url is not None and settings.gallery_url.startswith("postgresql://")
    assert "@postgres:5432/" in settings.gallery_url and "schema=" in settings.gallery_url
    assert settings.sessions_url is not None and settings.sessions_url.startswith("redis://")
    assert "@redis:6379/" in settings.sessions_url
    assert settings.port == 8080


# --- nginx ------------------------------------------------------------------------------------------------


def _nginx_text() -> str:
    return "\n".join(line.split("#", 1)[0] for line in (DEPLOY / "nginx.conf").read_text().splitlines())


def test_nginx_points_at_the_api_replicas(compose: dict[str, Any]) -> None:
    conf = _nginx_text()
    upstreams = re.findall(r"upstream\s+(\w+)\s*\{([^}]*)\}", conf)
    assert len(upstreams) == 1
    name, body = upstreams[0]
    servers = re.findall(r"server\s+([\w.-]+):(\d+)", body)
    api_port = compose["services"]["api"]["environment"]["ACTIVEFACE_PORT"]
    assert servers == [("api", str(api_port))]
    assert re.search(rf"proxy_pass\s+http://{name};", conf)
    # Published port -> nginx's listen port.
    listen = re.findall(r"listen\s+(\d+);", conf)
    published = compose["services"]["nginx"]["ports"][0].rsplit(":", 1)[1]
    assert listen == [published]
    # The health location the compose healthcheck uses exists.
    assert "location = /nginx-health" in conf
    assert "/nginx-health" in " ".join(compose["services"]["nginx"]["healthcheck"]["test"])


def test_nginx_never_replays_a_sent_post_and_lets_big_images_through() -> None:
    conf = _nginx_text()
    next_upstream = re.findall(r"proxy_next_upstream\s+([^;]+);", conf)
    # A sent POST /v1/next-move replayed on another replica would advance the session twice.
    assert next_upstream and all("non_idempotent" not in d for d in next_upstream)
    size = re.search(r"client_max_body_size\s+(\d+)([km]?);", conf)
    assert size is not None
    limit = int(size[1]) * {"": 1, "k": 1024, "m": 1024 * 1024}[size[2]]
    # The replica, not nginx, refuses oversized uploads (with the API's own error body).
    assert limit > Settings().max_upload_bytes


def test_nginx_config_passes_nginx_t(tmp_path: Path) -> None:
    binary = shutil.which("nginx")
    if binary is None:
        pytest.skip(
            "nginx is not installed (python -m bench.scaleout --nginx PATH runs it in front of replicas)"
        )
    conf = tmp_path / "nginx.conf"
    conf.write_text(render_nginx_conf(upstreams=["127.0.0.1:9"], listen_port=9, work_dir=tmp_path))
    result = subprocess.run(
        [binary, "-t", "-p", str(tmp_path), "-c", str(conf), "-e", str(tmp_path / "error.log"),
         "-g", f"pid {tmp_path / 'nginx.pid'};"],
        capture_output=True, text=True, timeout=30, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr


# --- Kubernetes -------------------------------------------------------------------------------------------


def _container(k8s: dict[str, dict[str, Any]]) -> dict[str, Any]:
    containers = k8s["Deployment"]["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1
    container: dict[str, Any] = containers[0]
    return container


def test_k8s_objects_and_kustomization(k8s: dict[str, dict[str, Any]]) -> None:
    assert {
        "Deployment",
        "Service",
        "HorizontalPodAutoscaler",
        "ConfigMap",
        "Secret",
        "PodDisruptionBudget",
        "Kustomization",
    } <= set(k8s)
    kustomization = k8s["Kustomization"]
    for resource in kustomization["resources"]:
        assert (K8S / resource).is_file(), resource
    # The Secret template (placeholder credentials) is never applied by `kubectl apply -k`.
    assert k8s["Secret"]["__file__"] not in kustomization["resources"]
    assert {i["name"] for i in kustomization["images"]} == {IMAGE.split(":")[0]}


def test_k8s_probes_hit_existing_routes_on_the_container_port(
    k8s: dict[str, dict[str, Any]], routes: set[str]
) -> None:
    container = _container(k8s)
    port_names = {p["name"]: p["containerPort"] for p in container["ports"]}
    probes = {
        kind: container[kind]["httpGet"] for kind in ("startupProbe", "readinessProbe", "livenessProbe")
    }
    assert probes["readinessProbe"]["path"] == "/readyz"
    assert probes["livenessProbe"]["path"] == "/healthz"
    for probe in probes.values():
        assert probe["path"] in routes
        assert probe["port"] in port_names
    assert port_names["http"] == int(k8s["ConfigMap"]["data"]["ACTIVEFACE_PORT"])
    assert container["image"] == IMAGE


def test_k8s_service_hpa_and_pdb_select_the_deployment(k8s: dict[str, dict[str, Any]]) -> None:
    deployment = k8s["Deployment"]
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    selector = deployment["spec"]["selector"]["matchLabels"]
    assert selector.items() <= pod_labels.items()
    service = k8s["Service"]["spec"]
    assert service["selector"].items() <= pod_labels.items()
    assert {p["targetPort"] for p in service["ports"]} <= {p["name"] for p in _container(k8s)["ports"]}
    assert k8s["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
    hpa = k8s["HorizontalPodAutoscaler"]["spec"]
    assert hpa["scaleTargetRef"] == {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "name": deployment["metadata"]["name"],
    }
    assert [m["resource"]["name"] for m in hpa["metrics"]] == ["cpu"]
    assert 2 <= hpa["minReplicas"] <= hpa["maxReplicas"]
    # CPU utilization is relative to the request: the HPA cannot work without one.
    resources = _container(k8s)["resources"]
    assert resources["requests"]["cpu"] and resources["requests"]["memory"] and resources["limits"]["memory"]


def test_k8s_environment_names_and_secret_references(k8s: dict[str, dict[str, Any]]) -> None:
    container = _container(k8s)
    config = k8s["ConfigMap"]
    secret = k8s["Secret"]
    assert set(config["data"]) <= SETTINGS_ENV
    assert [r["configMapRef"]["name"] for r in container["envFrom"]] == [config["metadata"]["name"]]
    for var in container["env"]:
        assert var["name"] in SETTINGS_ENV
        ref = var["valueFrom"]["secretKeyRef"]
        assert ref["name"] == secret["metadata"]["name"] and ref["key"] in secret["stringData"]
    # The keys file the ConfigMap names is the mounted Secret item.
    volumes = {v["name"]: v for v in k8s["Deployment"]["spec"]["template"]["spec"]["volumes"]}
    mounts = {m["name"]: m for m in container["volumeMounts"]}
    keys = volumes["api-keys"]["secret"]
    assert keys["secretName"] == secret["metadata"]["name"]
    (item,) = keys["items"]
    assert item["key"] in secret["stringData"]
    assert config["data"]["ACTIVEFACE_API_KEYS_FILE"] == f"{mounts['api-keys']['mountPath']}/{item['path']}"
    # A read-only root filesystem leaves the data dir and /tmp as the writable places.
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert mounts["data"]["mountPath"] == config["data"]["ACTIVEFACE_DATA_DIR"]


def test_k8s_configuration_is_accepted_by_settings(
    k8s: dict[str, dict[str, Any]], keys_file: Path, clean_env: pytest.MonkeyPatch
) -> None:
    env = dict(k8s["ConfigMap"]["data"])
    secret = k8s["Secret"]["stringData"]
    for var in _container(k8s)["env"]:
        env[var["name"]] = secret[var["valueFrom"]["secretKeyRef"]["key"]]
    env["ACTIVEFACE_API_KEYS_FILE"] = str(keys_file)
    settings = _settings_from(env, clean_env)
    assert settings.environment == "production" and settings.port == 8080 and settings.threads == 1
    assert settings.gallery_url is not None and settings.gallery_url.startswith("postgresql://")
    assert settings.sessions_url is not None and settings.sessions_url.startswith("rediss://")


def test_k8s_secret_template_keys_are_placeholders() -> None:
    """The template's key line is not a valid key: a pod started from it refuses to start."""
    from service.auth import KeyRing

    template = yaml.safe_load((K8S / "secret.example.yaml").read_text())
    lines = template["stringData"]["api-keys"].splitlines()
    with pytest.raises(ValueError):
        KeyRing.from_lines(lines)


def test_k8s_kustomization_renders() -> None:
    binary = shutil.which("kubectl")
    if binary is None:
        pytest.skip("kubectl is not installed")
    result = subprocess.run(
        [binary, "kustomize", str(K8S)], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stderr
    kinds = [doc["kind"] for doc in yaml.safe_load_all(result.stdout) if doc]
    assert sorted(kinds) == [
        "ConfigMap",
        "Deployment",
        "HorizontalPodAutoscaler",
        "PodDisruptionBudget",
        "Service",
    ]
