"""The deployment examples in deploy/ hold together: replicas share one database and advertise distinct
addresses, probes hit routes the app serves, the image installs the PostgreSQL driver."""

from __future__ import annotations

from pathlib import Path

import yaml

from app.main import create_app
from app.settings import Settings
from tests.app.conftest import ROOT

DEPLOY = ROOT / "deploy"


def _routes(tmp_path: Path) -> set[str]:
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path / 'x.db'}", viewer=False))
    return set(app.openapi()["paths"])


def test_compose_replicas_share_a_database_and_advertise_distinct_urls(tmp_path: Path) -> None:
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    replicas = {k: v for k, v in compose["services"].items() if k.startswith("semmap-")}
    assert len(replicas) >= 2
    envs = [v["environment"] for v in replicas.values()]
    assert len({e["SEMMAP_DATABASE_URL"] for e in envs}) == 1
    assert envs[0]["SEMMAP_DATABASE_URL"].startswith("postgresql+psycopg://")
    urls = [e["SEMMAP_ADVERTISE_URL"] for e in envs]
    assert len(set(urls)) == len(urls)
    for e in envs:  # every setting named is one semmap knows
        Settings(**{k.removeprefix("SEMMAP_").lower(): v for k, v in e.items() if k != "SEMMAP_DATABASE_URL"})
    caddy = (DEPLOY / "Caddyfile").read_text()
    assert all(f"{name}:8000" in caddy for name in replicas)
    assert "/api/v1/health" in caddy and "/api/v1/health" in _routes(tmp_path)
    assert '".[postgres]"' in (DEPLOY / "Dockerfile").read_text()
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'postgres = ["psycopg' in pyproject


def test_kubernetes_probes_hit_app_routes(tmp_path: Path) -> None:
    docs = list(yaml.safe_load_all((DEPLOY / "k8s" / "semmap.yaml").read_text()))
    deployment = next(d for d in docs if d["kind"] == "Deployment")
    container = deployment["spec"]["template"]["spec"]["containers"][0]
    routes = _routes(tmp_path)
    assert container["readinessProbe"]["httpGet"]["path"] == "/api/v1/ready" in routes
    assert container["livenessProbe"]["httpGet"]["path"] in routes
    env = {e["name"]: e for e in container["env"]}
    assert env["SEMMAP_ADVERTISE_URL"]["value"] == "http://$(POD_IP):8000" and "POD_IP" in env
    assert deployment["spec"]["replicas"] >= 2
