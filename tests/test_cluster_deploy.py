"""deploy/: the Grafana dashboard queries metrics the services export, the provisioning and
scrape files agree with it, and compose runs the router with TLS and credentials.
(``docker-compose config -q`` parses compose.yaml where it is installed; PyYAML is not a
dependency, so the other checks read it as text.)"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from common.metrics import ActorMetrics, LearnerMetrics, ReplayMetrics
from services.bench.cluster import histogram_quantile

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "gspl.json"


def _exported_names() -> set[str]:
    registry = CollectorRegistry()
    LearnerMetrics(registry), ReplayMetrics(registry)
    ActorMetrics(registry).goal_attempt("c__", "subgoal", True)  # labelled: needs a sample
    names = set()
    for family in registry.collect():
        names.add(family.name)
        names.update(sample.name for sample in family.samples)
    return names


def test_dashboard_queries_exported_metrics() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for panel in dashboard["panels"] for t in panel["targets"]]
    used = {name for expr in exprs for name in re.findall(r"\bgspl_[a-z_]+\b", expr)}
    exported = _exported_names()
    assert used and used <= exported, sorted(used - exported)
    titles = " ".join(panel["title"].lower() for panel in dashboard["panels"])
    for panel in ("env steps/s", "replay fill", "loss", "updates/s", "policy lag", "actors alive"):
        assert panel in titles
    assert "success rate per end goal" in titles and "restarts" in titles
    assert "greedy evaluation per end goal" in titles and "updates per env step" in titles
    ids = [panel["id"] for panel in dashboard["panels"]]
    assert len(ids) == len(set(ids))


def test_provisioning_and_scrape_jobs_match_the_dashboard() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    uids = {panel["datasource"]["uid"] for panel in dashboard["panels"]}
    datasource = (DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text()
    assert uids == {"gspl-prometheus"} and "uid: gspl-prometheus" in datasource
    provider = (DEPLOY / "grafana/provisioning/dashboards/gspl.yml").read_text()
    assert "path: /var/lib/grafana/dashboards" in provider
    prometheus = (DEPLOY / "prometheus.yml").read_text()
    jobs = re.findall(r"job_name: (\w+)", prometheus)
    assert jobs == ["replay", "learner", "actor"]
    exprs = [t["expr"] for panel in dashboard["panels"] for t in panel["targets"]]
    assert any('job="actor"' in e for e in exprs) and "dns_sd_configs" in prometheus
    compose = (DEPLOY / "compose.yaml").read_text()
    for service in ("zenohd:", "replay:", "learner:", "actor:", "prometheus:", "grafana:"):
        assert f"\n  {service}" in compose
    assert compose.count("--set=cluster.zenoh_router=tls/zenohd:7447") == 3
    assert compose.count("--set=cluster.zenoh_tls_ca=/run/secrets/zenoh_ca") == 3


def test_compose_router_uses_tls_credentials_and_per_role_secrets() -> None:
    compose = (DEPLOY / "compose.yaml").read_text()
    router = compose[compose.index("\n  zenohd:") : compose.index("\n  replay:")]
    for flag in ("- router", "--listen=tls/0.0.0.0:7447", "--users=/run/secrets/zenoh_users"):
        assert flag in router
    assert "--tls-cert=/run/secrets/zenoh_router_cert" in router
    for role in ("replay", "learner", "actor"):
        assert f"GSPL_ZENOH_CREDENTIALS_FILE: /run/secrets/zenoh_{role}" in compose
        assert f"file: ./secrets/{role}.cred" in compose
    script = (DEPLOY / "make-secrets.sh").read_text()
    made_files = ("ca.pem", "router.pem", "router.key", "users.txt")
    for made in (*made_files, "learner.key", "learner.pub", "replay.key", "replay.pub"):
        assert made in script and f"./secrets/{made}" in compose
    ignored = (DEPLOY.parent / ".gitignore").read_text().split()
    assert "deploy/secrets/" in ignored


def test_histogram_quantile_interpolates_within_buckets() -> None:
    buckets = [(0.01, 5.0), (0.1, 10.0), (float("inf"), 10.0)]
    assert histogram_quantile(0.5, buckets) == 0.01
    assert histogram_quantile(0.75, buckets) == pytest.approx(0.055)
    assert histogram_quantile(1.0, buckets) == pytest.approx(0.1)
    assert histogram_quantile(0.5, [(0.01, 0.0), (float("inf"), 4.0)]) == 0.01
    assert histogram_quantile(0.5, [(0.01, 0.0), (float("inf"), 0.0)]) is None
    assert histogram_quantile(0.5, []) is None
    with pytest.raises(ValueError, match="quantile"):
        histogram_quantile(1.5, buckets)


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="needs docker-compose")
def test_compose_file_parses() -> None:
    result = subprocess.run(
        ["docker-compose", "-f", str(DEPLOY / "compose.yaml"), "config", "-q"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
