"""`gspl graph` commands, run through the real console entry point."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from services.cli.main import app

RUNNER = CliRunner()


def test_stats_json_has_the_paper_figures():
    result = RUNNER.invoke(app, ["graph", "stats", "--json"])
    assert result.exit_code == 0, result.output
    stats = json.loads(result.stdout)
    assert stats["structures"] == 156 and stats["edges"] == 186
    assert stats["mean_path_length_end_goals"] == 6.63
    one = json.loads(RUNNER.invoke(app, ["graph", "stats", "--json", "--max-height", "1"]).stdout)
    assert (one["goals"], one["end_goals"], one["goals_by_height"]) == (4, 3, [4])


def test_plan_prints_one_name_a_line_and_json():
    result = RUNNER.invoke(app, ["graph", "plan", "___", "_b_,_r_"])
    assert result.exit_code == 0
    assert result.stdout.split() == ["_b_", "_b_,_r_"]
    as_json = RUNNER.invoke(app, ["graph", "plan", "c__", "c_c,_r_", "--json"])
    assert json.loads(as_json.stdout) == ["c_c", "c_c,_r_"]


def test_unreachable_goal_exits_non_zero_with_a_message():
    result = RUNNER.invoke(app, ["graph", "plan", "_r_", "c_c"])
    assert result.exit_code == 2
    assert "cannot be reached" in result.stderr


def test_bad_name_exits_non_zero():
    result = RUNNER.invoke(app, ["graph", "show", "c_c,_q_"])
    assert result.exit_code == 2
    assert "unknown layer '_q_'" in result.stderr


def test_show_draws_layers_top_first():
    result = RUNNER.invoke(app, ["graph", "show", "c_c,_b_,_r_"])
    assert result.exit_code == 0
    lines = result.stdout.splitlines()
    assert lines[0].endswith("_r_") and lines[2].endswith("c_c")
    assert "blocks 4" in result.stdout


def test_stats_with_novel_objects_and_an_unknown_letter():
    both = json.loads(RUNNER.invoke(app, ["graph", "stats", "--json", "--objects", "t,y"]).stdout)
    assert both["objects"] == "t,y"
    assert (both["structures"], both["edges"], both["goals"], both["end_goals"]) == (
        1332,
        1694,
        968,
        485,
    )
    assert both["novel_goals"] == 968 - 124
    only_y = RUNNER.invoke(app, ["graph", "stats", "--json", "--objects", "y", "-H", "3"])
    assert json.loads(only_y.stdout)["end_goals_by_max_height"] == [4, 13, 40]
    bad = RUNNER.invoke(app, ["graph", "stats", "--objects", "t,q"])
    assert bad.exit_code == 2
    assert "unknown novel object 'q'" in bad.stderr


def test_plan_and_show_with_novel_objects():
    result = RUNNER.invoke(app, ["graph", "plan", "___", "_b_,t_t", "--objects", "t"])
    assert result.exit_code == 0, result.output
    assert result.stdout.split() == ["_b_", "_b_,t__", "_b_,t_t"]
    assert RUNNER.invoke(app, ["graph", "show", "y_y,t_t", "--novel"]).exit_code == 0
    without = RUNNER.invoke(app, ["graph", "show", "y_y"])
    assert without.exit_code == 2 and "needs the novel object 'y'" in without.stderr
