"""The planner service: a queryable on ``keys.plan`` answering plan requests as JSON.

See services.planner.query for the request and answer documents. Malformed requests are
counted in gspl_planner_malformed_messages_total and answered ``{"error": ...}``.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from common.bus import Keys
from common.metrics import PlannerMetrics
from services.planner.query import MalformedQuery, answer, parse_request
from services.planner.search import Planner


class PlannerService:
    """Serves plans over one goal graph."""

    def __init__(self, run: str, planner: Planner, metrics: PlannerMetrics) -> None:
        self.keys = Keys(run)
        self.planner = planner
        self.metrics = metrics
        self._declared: list[Any] = []

    def handle(self, payload: bytes) -> dict[str, Any]:
        """The answer document for one request payload, counting it."""
        try:
            start, goal = parse_request(payload)
        except MalformedQuery as e:
            self.metrics.malformed.inc()
            return {"error": f"malformed plan request: {e}"}
        result = answer(self.planner, start, goal)
        self.metrics.queries.labels(outcome="plan" if "plan" in result else "error").inc()
        return result

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            query.reply(self.keys.plan, json.dumps(self.handle(payload)))

    def start(self, session: zenoh.Session) -> None:
        """Declare the queryable and the liveliness token."""
        self._declared.append(session.declare_queryable(self.keys.plan, self._on_query))
        self._declared.append(session.liveliness().declare_token(self.keys.alive("planner", 0)))

    def close(self) -> None:
        """Undeclare everything (the caller closes the session)."""
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
