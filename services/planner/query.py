"""The planner service's request/answer logic, without transport.

A request is a JSON object ``{"start": <structure name>, "goal": <structure name>}`` of
at most ``MAX_QUERY_BYTES`` bytes; the answer is ``{"plan": [<names>]}`` (subgoals from
start to goal, goal last, start excluded) or ``{"error": "<why>"}`` for a bad name or
an unreachable goal. Anything that is not such an object is malformed.
"""

from __future__ import annotations

import json
from typing import Any

from common.goal_graph import StructureError
from services.planner.search import NoPathError, Planner

MAX_QUERY_BYTES = 4096
REQUEST_KEYS = frozenset({"start", "goal"})


class MalformedQuery(ValueError):
    """A request that is not a bounded JSON object with string "start" and "goal"."""


def parse_request(payload: bytes) -> tuple[str, str]:
    """(start, goal) names of a request; raises MalformedQuery naming what is wrong."""
    if len(payload) > MAX_QUERY_BYTES:
        raise MalformedQuery(f"request of {len(payload)} bytes exceeds {MAX_QUERY_BYTES}")
    try:
        request = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MalformedQuery(f"request is not UTF-8 JSON: {e}") from None
    except RecursionError:
        raise MalformedQuery("request nests too deeply") from None
    if not isinstance(request, dict):
        raise MalformedQuery(f"request must be a JSON object, got {type(request).__name__}")
    missing = sorted(REQUEST_KEYS - set(request))
    if missing:
        raise MalformedQuery(f"request lacks {missing[0]!r}")
    extra = sorted(set(request) - REQUEST_KEYS)
    if extra:
        raise MalformedQuery(f"request holds unknown key {extra[0]!r}")
    for key in ("start", "goal"):
        if not isinstance(request[key], str):
            raise MalformedQuery(f"request {key!r} must be a string structure name")
    return request["start"], request["goal"]


def answer(planner: Planner, start: str, goal: str) -> dict[str, Any]:
    """The plan between two structure names, or the error naming why there is none."""
    graph = planner.graph
    try:
        path = planner.plan(graph.index(start), graph.index(goal))
    except (StructureError, NoPathError) as e:
        return {"error": str(e)}
    return {"plan": [graph.name(i) for i in path]}
