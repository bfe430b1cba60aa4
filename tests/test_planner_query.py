"""Plan requests of the planner service: parsing with exact errors, answers by name."""

from __future__ import annotations

import json

import pytest

from common.goal_graph import default_graph
from services.planner.query import MAX_QUERY_BYTES, MalformedQuery, answer, parse_request
from services.planner.search import Planner

PLANNER = Planner(default_graph())


def test_answer_names_the_canonical_plan():
    assert answer(PLANNER, "", "c_c,_b_,_r_") == {"plan": ["c__", "c_c", "c_c,_b_", "c_c,_b_,_r_"]}
    assert answer(PLANNER, "c_c", "c_c") == {"plan": []}


def test_answer_explains_no_path_and_bad_names():
    assert "cannot be reached" in answer(PLANNER, "c__", "__c")["error"]
    assert "unknown layer 'q'" in answer(PLANNER, "", "q")["error"]


def test_parse_request_reads_start_and_goal():
    assert parse_request(json.dumps({"start": "c__", "goal": "c_c"}).encode()) == ("c__", "c_c")


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"\xff\xfe", "not UTF-8 JSON"),
        (b"{", "not UTF-8 JSON"),
        (b"[1, 2]", "must be a JSON object, got list"),
        (b'{"goal": "c__"}', "lacks 'start'"),
        (b'{"start": "", "goal": "c__", "x": 1}', "unknown key 'x'"),
        (b'{"start": 1, "goal": "c__"}', "'start' must be a string"),
        (b" " * (MAX_QUERY_BYTES + 1), f"exceeds {MAX_QUERY_BYTES}"),
    ],
)
def test_malformed_requests_name_the_problem(payload, message):
    with pytest.raises(MalformedQuery, match=message):
        parse_request(payload)
