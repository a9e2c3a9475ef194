"""The Kubernetes manifests (deploy/k8s/): schema-valid for the Kubernetes versions they claim, strictly
(an unknown or misspelt field fails), and consistent with the service they run — probe paths are the REST
app's routes, ports are the service's, limits are set, the pod runs as the image's non-root user, the HPA
scales this Deployment.

kubernetes-validate carries the Kubernetes JSON schemas in the package, so nothing is fetched.
"""

from __future__ import annotations

import copy
import os
import re
import shutil
import socket
import subprocess
from pathlib import Path
from typing import Any

import pytest

kubernetes_validate = pytest.importorskip(
    "kubernetes_validate", reason="kubernetes-validate is in the dev extra: pip install -e '.[dev]'"
)
yaml = pytest.importorskip("yaml", reason="pyyaml is in the dev extra: pip install -e '.[dev]'")

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
#: The oldest Kubernetes the manifests are written for, and the newest schema set checked.
KUBERNETES_VERSIONS = ("1.29", "1.37")
POD_LABEL = "app.kubernetes.io/name"


def load(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def manifests() -> list[tuple[Path, dict[str, Any]]]:
    found = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name != "kustomization.yaml":
            found += [(path, doc) for doc in load(path)]
    return found


def one(kind: str) -> dict[str, Any]:
    docs = [doc for _, doc in manifests() if doc["kind"] == kind]
    assert len(docs) == 1, f"expected one {kind}, found {len(docs)}"
    return docs[0]


def container(deployment: dict[str, Any]) -> dict[str, Any]:
    (main,) = [c for c in deployment["spec"]["template"]["spec"]["containers"] if c["name"] == "lasernet"]
    return main


def env(deployment: dict[str, Any]) -> dict[str, str]:
    return {e["name"]: e.get("value") for e in container(deployment).get("env", [])}


def apply_json_patch(doc: dict[str, Any], operations: list[dict[str, Any]]) -> dict[str, Any]:
    """RFC 6902 ``add`` operations (what the components use) applied to a copy of ``doc``."""
    out = copy.deepcopy(doc)
    for op in operations:
        assert op["op"] == "add", f"only 'add' is supported here, got {op['op']!r}"
        *parents, last = op["path"].lstrip("/").split("/")
        node: Any = out
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        if isinstance(node, list):
            node.insert(len(node) if last == "-" else int(last), op["value"])
        else:
            node[last] = op["value"]
    return out


def with_api_keys(deployment: dict[str, Any]) -> dict[str, Any]:
    component = load(K8S / "api-keys" / "kustomization.yaml")[0]
    (patch,) = component["patches"]
    assert (
        patch["target"]["kind"] == "Deployment" and patch["target"]["name"] == deployment["metadata"]["name"]
    )
    return apply_json_patch(deployment, yaml.safe_load(patch["patch"]))


# ------------------------------------------------------------------------------------------ schemas


@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_every_manifest_is_schema_valid_strictly(version: str) -> None:
    found = manifests()
    assert {doc["kind"] for _, doc in found} >= {
        "Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
    }  # fmt: skip
    for path, doc in found:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            where = ".".join(str(p) for p in exc.path)
            pytest.fail(
                f"{path.name}: {doc['kind']} invalid for Kubernetes {version} at {where}: {exc.message}"
            )


@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_the_api_keys_component_gives_a_valid_deployment(version: str) -> None:
    deployment = with_api_keys(one("Deployment"))
    kubernetes_validate.validate(deployment, version, strict=True)
    spec = deployment["spec"]["template"]["spec"]
    (volume,) = [v for v in spec["volumes"] if v["name"] == "api-keys"]
    (mount,) = [m for m in container(deployment)["volumeMounts"] if m["name"] == "api-keys"]
    assert mount["readOnly"] is True and "items" not in volume["secret"]
    # The file the service reads is a key of the mounted Secret.
    keys_file = env(deployment)["LASERNET_API_KEYS_FILE"]
    assert Path(keys_file).parent == Path(mount["mountPath"])
    assert volume["secret"]["secretName"] in (K8S / "README.md").read_text()
    assert Path(keys_file).name in (K8S / "README.md").read_text()  # the README's create-secret command


def test_the_validator_rejects_broken_manifests() -> None:
    deployment = one("Deployment")
    typo = copy.deepcopy(deployment)
    probe = container(typo).pop("readinessProbe")
    container(typo)["readinesProbe"] = probe  # misspelt: a real cluster would silently ignore it
    with pytest.raises(kubernetes_validate.ValidationError, match="readinesProbe"):
        kubernetes_validate.validate(typo, KUBERNETES_VERSIONS[0], strict=True)
    wrong_type = copy.deepcopy(deployment)
    container(wrong_type)["ports"][0]["containerPort"] = "eight thousand"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(wrong_type, KUBERNETES_VERSIONS[0], strict=False)


def test_validation_needs_no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("kubernetes-validate tried to open a network connection")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    for _, doc in manifests():
        kubernetes_validate.validate(doc, KUBERNETES_VERSIONS[-1], strict=True)


def test_kustomization_lists_every_manifest() -> None:
    kustomization = load(K8S / "kustomization.yaml")[0]
    assert kustomization["kind"] == "Kustomization"
    listed = set(kustomization["resources"])
    on_disk = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert listed == on_disk
    (image,) = kustomization["images"]
    assert container(one("Deployment"))["image"].split(":")[0] == image["name"]
    component = load(K8S / "api-keys" / "kustomization.yaml")[0]
    assert component["kind"] == "Component"


def test_kubectl_kustomize_renders_the_same_objects(tmp_path: Path) -> None:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl is not installed: the rendering check needs its built-in kustomize")
    shutil.copytree(K8S, tmp_path / "base")
    overlay = tmp_path / "overlay"
    overlay.mkdir()
    (overlay / "kustomization.yaml").write_text(
        "apiVersion: kustomize.config.k8s.io/v1beta1\nkind: Kustomization\n"
        "resources: [../base]\ncomponents: [../base/api-keys]\n"
    )
    for folder, expect_keys in ((tmp_path / "base", False), (overlay, True)):
        rendered = subprocess.run(
            [kubectl, "kustomize", str(folder)], capture_output=True, text=True, timeout=60, check=True
        ).stdout
        docs = {doc["kind"]: doc for doc in yaml.safe_load_all(rendered) if doc}
        assert set(docs) == {doc["kind"] for _, doc in manifests()}
        for doc in docs.values():
            kubernetes_validate.validate(doc, KUBERNETES_VERSIONS[0], strict=True)
        deployment = one("Deployment")
        expected = with_api_keys(deployment) if expect_keys else deployment
        assert docs["Deployment"]["spec"] == expected["spec"]


# ------------------------------------------------------------------------------------------ properties


def test_probes_hit_the_rest_apps_health_routes_on_its_http_port() -> None:
    from service.engine import DetectionEngine
    from service.rest import create_app
    from service.settings import ServiceSettings

    settings = ServiceSettings()
    # The app's own declaration of its routes (its OpenAPI document): path -> methods.
    routes = create_app(settings, engine=DetectionEngine(settings)).openapi()["paths"]
    deployment = one("Deployment")
    main = container(deployment)
    ports = {p["name"]: p["containerPort"] for p in main["ports"]}
    variables = env(deployment)
    http_port = int(variables.get("LASERNET_HTTP_PORT", settings.http_port))
    grpc_port = int(variables.get("LASERNET_GRPC_PORT", settings.grpc_port))
    assert ports == {"http": http_port, "grpc": grpc_port}
    assert (http_port, grpc_port) == (settings.http_port, settings.grpc_port)  # the documented defaults
    paths = {}
    for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
        probe = main[kind]["httpGet"]
        assert ports.get(probe["port"], probe["port"]) == http_port, kind
        assert "get" in routes.get(probe["path"], {}), f"{kind}: GET {probe['path']} is not a REST route"
        paths[kind] = probe["path"]
    assert paths == {
        "startupProbe": "/v2/health/ready",  # model loaded and warm
        "readinessProbe": "/v2/health/ready",
        "livenessProbe": "/v2/health/live",
    }
    startup = main["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 60  # room for a model load
    scrape = deployment["spec"]["template"]["metadata"]["annotations"]
    assert int(scrape["prometheus.io/port"]) == http_port and "get" in routes[scrape["prometheus.io/path"]]
    assert variables["LASERNET_HOST"] == "0.0.0.0"


def test_resources_and_shutdown_grace() -> None:
    from service.settings import ServiceSettings

    deployment = one("Deployment")
    resources = container(deployment)["resources"]
    for part in ("requests", "limits"):
        assert set(resources[part]) >= {"cpu", "memory"}, part
    # The service sizes its threads from the CPU limit: a whole number of CPUs, at least one.
    cpu = resources["limits"]["cpu"]
    assert re.fullmatch(r"[1-9]\d*", str(cpu)), f"CPU limit {cpu!r} is not a whole number of CPUs"
    grace = float(env(deployment).get("LASERNET_SHUTDOWN_GRACE_S", ServiceSettings().shutdown_grace_s))
    # The kubelet counts the preStop sleep (routing catches up meanwhile) against the same period.
    command = container(deployment)["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep" and len(command) == 2
    pre_stop = float(command[1])
    assert 1 <= pre_stop <= 15
    assert deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] > pre_stop + grace


def test_every_lasernet_variable_is_a_setting_and_the_settings_take_its_value(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The settings ignore variables they do not know (other tools share the prefix), so a misspelt name in
    the manifest (LASERNET_SHUTDOWN_GRACE for LASERNET_SHUTDOWN_GRACE_S) would silently run the default:
    each name the Deployment sets, the API-keys component's included, is a setting, and its value parses."""
    from pydantic import TypeAdapter

    from service.settings import ENV_PREFIX, ServiceSettings

    known = {ENV_PREFIX + name.upper() for name in ServiceSettings.model_fields}
    for deployment in (one("Deployment"), with_api_keys(one("Deployment"))):
        variables = {name: value for name, value in env(deployment).items() if name.startswith(ENV_PREFIX)}
        assert variables, "the Deployment sets no LASERNET_ variable"
        assert not set(variables) - known, f"not settings: {sorted(set(variables) - known)}"
    for name in list(os.environ):
        if name.startswith(ENV_PREFIX):
            monkeypatch.delenv(name)
    values = {name: value for name, value in env(one("Deployment")).items() if name.startswith(ENV_PREFIX)}
    for name, value in values.items():
        assert value is not None, f"{name}: a literal value expected in the base Deployment"
        monkeypatch.setenv(name, value)
    settings = ServiceSettings()  # the manifest's values validate
    for name, value in values.items():
        field = name.removeprefix(ENV_PREFIX).lower()
        expected = TypeAdapter(ServiceSettings.model_fields[field].annotation).validate_python(value)
        assert getattr(settings, field) == expected, f"{name}={value!r} was not what the settings took"


def test_the_pod_runs_unprivileged_as_the_images_user() -> None:
    deployment = one("Deployment")
    pod = deployment["spec"]["template"]["spec"]
    security = container(deployment)["securityContext"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] != 0
    assert security["allowPrivilegeEscalation"] is False
    assert security["readOnlyRootFilesystem"] is True
    assert security["capabilities"]["drop"] == ["ALL"]
    # Service links would put <SERVICE>_PORT=tcp://... variables in the LASERNET_ prefix's way
    assert pod["enableServiceLinks"] is False
    # A read-only root needs a writable /tmp (the image's working directory).
    mounts = {m["mountPath"]: m["name"] for m in container(deployment)["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    assert "emptyDir" in volumes[mounts["/tmp"]]
    dockerfile = ROOT / "Dockerfile"
    if dockerfile.is_file():
        user = re.search(r"^USER\s+(\d+)(?::(\d+))?", dockerfile.read_text(), re.MULTILINE)
        assert user, "the Dockerfile names no numeric USER"
        assert pod["securityContext"]["runAsUser"] == int(user.group(1))


def test_service_hpa_and_pdb_point_at_the_deployment() -> None:
    deployment = one("Deployment")
    name = deployment["metadata"]["name"]
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    selector = deployment["spec"]["selector"]["matchLabels"]
    assert selector.items() <= pod_labels.items()
    assert "replicas" not in deployment["spec"]  # the HPA owns the count

    service = one("Service")
    assert service["spec"]["selector"].items() <= pod_labels.items()
    container_ports = {p["name"]: p["containerPort"] for p in container(deployment)["ports"]}
    service_ports = {p["name"]: p for p in service["spec"]["ports"]}
    assert set(service_ports) == set(container_ports)
    for port_name, port in service_ports.items():
        assert port["targetPort"] in container_ports and port["port"] == container_ports[port_name]
    assert service_ports["grpc"]["appProtocol"] == "grpc"

    hpa = one("HorizontalPodAutoscaler")
    assert hpa["apiVersion"] == "autoscaling/v2"
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": name}
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu" and metric["resource"]["target"]["type"] == "Utilization"
    assert 2 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]

    pdb = one("PodDisruptionBudget")
    assert pdb["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
    # The budget leaves room to evict at least one pod when the HPA runs its minimum.
    assert (
        pdb["spec"].get("maxUnavailable", 0) >= 1 or pdb["spec"]["minAvailable"] < hpa["spec"]["minReplicas"]
    )
