"""The router's access control for one run: what each role may send and receive.

A client logs in as its role (``replay``, ``learner``, ``actor``, ``planner``; the user
names of the router's credentials file). Everything not granted here is denied, in both
directions:

- replay serves the episode, sample and status queryables;
- the learner puts weights (and hears of the actors' subscriptions, which its publisher
  needs), serves the latest-weights queryable and the inference role's act queryable, and
  queries sample and status;
- actors subscribe to weights, query the latest weights, ask for actions (central
  inference), insert episodes (a query on the episode key), query status and put their
  stats;
- the planner serves the plan queryable;
- each role declares liveliness tokens under its own ``alive/<role>/`` key only.

"Ingress" is what the router accepts from a client, "egress" what it forwards to one.
"""

from __future__ import annotations

from typing import Any

from common.bus import Keys

ROLE_USERS = ("replay", "learner", "actor", "planner")
"""The user names the access control knows; a user is granted its role's rules."""


def _serve(key: str) -> list[tuple[str, str, str]]:
    """A queryable at ``key``: declared and answered by this role, its queries delivered."""
    return [
        ("declare_queryable", "ingress", key),
        ("query", "egress", key),
        ("reply", "ingress", key),
    ]


def _ask(key: str) -> list[tuple[str, str, str]]:
    """Queries to ``key`` and their replies."""
    return [("query", "ingress", key), ("reply", "egress", key)]


def role_grants(run: str) -> dict[str, list[tuple[str, str, str]]]:
    """(message, flow, key expression) triples each role is allowed."""
    keys = Keys(run)
    alive = {
        role: ("liveliness_token", "ingress", f"{keys.root}/alive/{role}/**") for role in ROLE_USERS
    }
    return {
        "replay": [
            *_serve(keys.episodes),
            *_serve(keys.sample),
            *_serve(keys.replay_status),
            alive["replay"],
        ],
        "learner": [
            ("put", "ingress", keys.weights),
            ("declare_subscriber", "egress", keys.weights),  # its publisher learns who listens
            *_serve(keys.weights_latest),
            *_serve(keys.act),
            *_ask(keys.sample),
            *_ask(keys.replay_status),
            alive["learner"],
        ],
        "actor": [
            ("declare_subscriber", "ingress", keys.weights),
            ("put", "egress", keys.weights),
            *_ask(keys.weights_latest),
            *_ask(keys.act),
            *_ask(keys.episodes),
            *_ask(keys.replay_status),
            ("put", "ingress", keys.all_stats),
            alive["actor"],
        ],
        "planner": [*_serve(keys.plan), alive["planner"]],
    }


def access_control(run: str) -> dict[str, Any]:
    """The ``access_control`` block of the router's Zenoh configuration for ``run``."""
    rules, policies = [], []
    for role, grants in role_grants(run).items():
        ids = []
        for i, (message, flow, key) in enumerate(grants):
            rule_id = f"{role}-{i}"
            rules.append(
                {
                    "id": rule_id,
                    "permission": "allow",
                    "flows": [flow],
                    "messages": [message],
                    "key_exprs": [key],
                }
            )
            ids.append(rule_id)
        policies.append({"rules": ids, "subjects": [role]})
    subjects = [{"id": role, "usernames": [role]} for role in ROLE_USERS]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
