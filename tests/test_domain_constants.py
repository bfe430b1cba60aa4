"""The block domain's constants are defined once: in the domain's package
``services/blocks/`` (its geometry in ``geometry.py``) and the observation format (image
sizes, in-hand range, platform top, block size) in ``common/episode.py``, which the geometry
imports. No other module assigns, at module level, a number under a domain name, so no copy
can drift."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = Path("services/blocks")
OBSERVATION_FORMAT = Path("common/episode.py")
DOMAIN_WORDS = (
    "WORKSPACE", "PLATFORM", "BLOCK", "BRICK", "ROOF", "CUBE", "CYLINDER", "HEIGHTMAP",
    "HAND", "IMAGE", "RES", "FOOTPRINT", "LAYER", "GRIPPER", "FRICTION", "GRAVITY",
)  # fmt: skip


def _numeric_constants(path: Path) -> dict[str, object]:
    """Module-level UPPER_CASE names bound to a number or a tuple of numbers."""
    found: dict[str, object] = {}
    for node in ast.parse(path.read_text()).body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if isinstance(node, ast.AnnAssign) and node.value is not None:
            targets = [node.target]
        for target in targets:
            if not (isinstance(target, ast.Name) and target.id.isupper()):
                continue
            try:
                value = ast.literal_eval(node.value)  # type: ignore[arg-type]
            except ValueError:
                continue
            items = value if isinstance(value, tuple) else (value,)
            if items and all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
                found[target.id] = value
    return found


def _modules() -> list[Path]:
    return sorted(
        p.relative_to(ROOT) for d in ("common", "services") for p in (ROOT / d).rglob("*.py")
    )


def test_the_definers_hold_the_domain_constants() -> None:
    geometry = _numeric_constants(ROOT / "services/blocks/geometry.py")
    episode = _numeric_constants(ROOT / "common/episode.py")
    assert {"WORKSPACE_X", "WORKSPACE_Y", "PLATFORM_CENTER", "CUBE_SIDE_OFFSET"} <= geometry.keys()
    assert {
        "HEIGHTMAP_SIZE",
        "IN_HAND_SIZE",
        "IN_HAND_MAX_M",
        "PLATFORM_TOP_M",
        "BLOCK_SIZE_M",
    } <= (episode.keys())
    assert not geometry.keys() & episode.keys()


def test_no_other_module_defines_a_domain_constant() -> None:
    copies = [
        f"{path}: {name} = {value!r}"
        for path in _modules()
        if path != OBSERVATION_FORMAT and DOMAIN not in path.parents
        for name, value in _numeric_constants(ROOT / path).items()
        if set(name.split("_")) & set(DOMAIN_WORDS)
    ]
    assert not copies, "domain constants defined outside their module:\n" + "\n".join(copies)
