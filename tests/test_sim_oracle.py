"""The scripted oracle on a handful of goals, and the `gspl sim` / `gspl bench sim` commands."""

from __future__ import annotations

import json

import pytest
from PIL import Image
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.bench.sim import run_sim_bench
from services.blocks.env import BlockEnv
from services.blocks.oracle import Oracle, Target, build_plan
from services.cli.main import app

G = default_graph()


def test_build_plan_is_bottom_up_left_cube_first() -> None:
    plan = build_plan(G, G.index("c_c,_b_,_r_"))
    assert plan == [
        Target("cube", "left", 0, G.index("c__")),
        Target("cube", "right", 0, G.index("c_c")),
        Target("brick", "centre", 1, G.index("c_c,_b_")),
        Target("roof", "centre", 2, G.index("c_c,_b_,_r_")),
    ]
    assert [t.side for t in build_plan(G, G.index("__c"))] == ["right"]


@pytest.mark.parametrize(
    "name",
    ["c__", "_r_", "c_c,c_c,c_c,c_c,c_c", "_b_,c_c,_b_,c_c,_r_", "c_c,_b_,c_c,_b_,c__"],
)
def test_oracle_builds_goals_and_agrees_with_the_abstraction(name: str) -> None:
    goal = G.index(name)
    with BlockEnv(G, seed=2) as env:
        oracle = Oracle(env)
        for _ in range(2):
            result = oracle.run(goal)
            assert result.success, env.reading().reason
            assert result.disagreements == 0 and result.failed_picks == 0
            assert result.steps == 2 * G.num_blocks(goal)
            assert result.progress == 1.0 and not result.left_workspace


def test_oracle_builds_a_goal_with_novel_objects() -> None:
    graph = G.extended()
    goal = graph.index("c_c,_b_,y_y,_b_,t_t")
    with BlockEnv(graph, seed=4) as env:
        result = Oracle(env).run(goal)
    assert result.success and result.disagreements == 0


def test_cli_oracle_prints_one_json_document() -> None:
    result = CliRunner().invoke(
        app, ["sim", "oracle", "--goals", "_b_;c_c,_r_", "--trials", "2", "--seed", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["episodes"] == 4 and doc["overall_success"] == 1.0
    assert set(doc["per_goal"]) == {"_b_", "c_c,_r_"}
    assert doc["per_goal"]["c_c,_r_"]["steps"] == 12


def test_cli_oracle_takes_novel_objects() -> None:
    args = ["sim", "oracle", "--goals", "novel1", "--trials", "1", "--json"]
    result = CliRunner().invoke(app, [*args, "--objects", "t"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert set(doc["per_goal"]) == {"t__", "t_t"} and doc["overall_success"] == 1.0
    both = json.loads(CliRunner().invoke(app, [*args, "--novel"]).stdout)
    assert set(both["per_goal"]) == {"t__", "t_t", "y__", "y_y"}
    bad = CliRunner().invoke(app, [*args, "--objects", "z"])
    assert bad.exit_code == 2 and "unknown novel object 'z'" in bad.stderr


def test_cli_oracle_rejects_a_bad_goal_set() -> None:
    result = CliRunner().invoke(app, ["sim", "oracle", "--goals", "c_q", "--json"])
    assert result.exit_code == 2
    assert "unknown layer 'c_q'" in result.stderr


def test_cli_snapshot_writes_a_png(tmp_path) -> None:
    out = tmp_path / "s.png"
    result = CliRunner().invoke(
        app, ["sim", "snapshot", "c_c,_b_", "--out", str(out), "--width", "64", "--height", "48"]
    )
    assert result.exit_code == 0, result.output
    assert "platform reads c_c,_b_" in result.stdout
    with Image.open(out) as image:
        assert image.size == (64, 48) and image.mode == "RGB"


def test_sim_bench_reports_its_figures() -> None:
    figures = run_sim_bench(episodes=3, random_episodes=2, seed=0)
    assert figures["oracle_success"] == 1.0
    timed = ("steps_per_s_oracle", "steps_per_s_random", "reset_ms", "render_ms", "peak_rss_mb")
    for key in (*timed, "side_view_ms", "cross_view_ms"):
        assert figures[key] > 0, key
    assert "rss_growth_mb" in figures
