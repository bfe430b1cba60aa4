"""The learned abstraction: pair collection, the chunk format, the augmentation and the
classifier's learning signal (acting with it: tests/test_abstraction_acting.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.augment import augment, batch_augmenter, perlin_noise
from common.batch import TensorBatch
from common.episode import quantize
from common.goal_graph import AbstractState, default_graph
from services.abstraction.classifier import (
    RETIRED,
    SideViewNet,
    load_classifier,
    save_classifier,
)
from services.abstraction.collect import (
    CollectOptions,
    collect,
    read_frame,
    scene_steps,
    shuffled_pairs,
)
from services.abstraction.dataset import (
    MANIFEST,
    DataError,
    Pairs,
    load_pairs,
    read_chunk,
    write_chunk,
)
from services.abstraction.evaluate import accuracy_report, margin_report, rule_report
from services.abstraction.train import (
    TrainOptions,
    held_out_mask,
    lr_schedule,
    scene_split,
    train_classifier,
)
from services.blocks.abstraction import RULES, touches_platform
from services.blocks.env import BlockEnv
from services.blocks.oracle import build_plan
from tests.classifier_files import round_trip

GRAPH = default_graph()
HM_MAX = 0.04  # heightmap range of Λ1


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


# --- collection --------------------------------------------------------------------------------


def test_frames_are_side_views_with_the_privileged_state_of_their_scene() -> None:
    options = CollectOptions(max_height=2, wrong_place_prob=0.5, yaw_noise_rad=0.05)
    rng = np.random.default_rng(0)
    states, xs = [], []
    with BlockEnv(GRAPH, seed=1, reset_yaw_noise=options.yaw_noise_rad) as env:
        for goal in GRAPH.goals(2)[::2]:
            for _ in scene_steps(env, goal, rng, options):
                frame = read_frame(env, options.side_supersample)
                assert frame.image.shape == (72, 72) and frame.image.dtype == np.float32
                assert np.array_equal(frame.image, env.side_view())
                assert frame.state == env.abstract_state()
                states.append(frame.state)
                xs += [p.position[0] for p in env.poses() if touches_platform(p)]
    assert len(states) >= 24
    assert states[0] == AbstractState(GRAPH.root, False)  # every scene starts at reset
    assert any(s.flag for s in states), "misplacements give flagged states"
    assert any(GRAPH.height(s.structure) == 2 for s in states)
    assert np.ptp(xs) > 0.02  # the bottom layer is not always on the centre line


def test_pairs_are_built_in_either_order() -> None:
    goal = GRAPH.index("c_c,c_c")
    rng = np.random.default_rng(0)
    plans = [shuffled_pairs(GRAPH, build_plan(GRAPH, goal), rng) for _ in range(16)]
    firsts = {(GRAPH.name(p[0].structure), p[0].side) for p in plans}
    assert firsts == {("c__", "left"), ("__c", "right")}
    assert {GRAPH.name(p[2].structure) for p in plans} == {"c_c,c__", "c_c,__c"}
    assert all([t.structure for t in p][1::2] == [3, goal] for p in plans)


def test_reset_yaw_noise_is_bounded_and_off_by_default() -> None:
    goal = GRAPH.index("c_c,_b_")
    with BlockEnv(GRAPH, seed=2) as plain, BlockEnv(GRAPH, seed=2, reset_yaw_noise=0.05) as noisy:
        plain.reset(goal)
        noisy.reset(goal)
        assert all(np.allclose(p.rotation, np.eye(3)) for p in plain.poses())
        yaws = [np.arctan2(p.rotation[1, 0], p.rotation[0, 0]) for p in noisy.poses()]
    assert all(abs(y) <= 0.05 + 1e-6 for y in yaws) and any(abs(y) > 1e-3 for y in yaws)
    with pytest.raises(ValueError, match="reset_yaw_noise"):
        BlockEnv(GRAPH, reset_yaw_noise=-0.1)


def test_collect_writes_chunks_that_load_back_as_recorded(tmp_path: Path) -> None:
    seen: list[tuple[np.ndarray, AbstractState, int, float, str]] = []
    manifest = collect(
        tmp_path / "d",
        GRAPH,
        40,
        CollectOptions(max_height=2, seed=3),
        chunk=16,
        on_pair=lambda f, scene: seen.append((f.image, f.state, scene, f.margin_m, f.margin_rule)),
    )
    assert manifest["pairs"] == 40 and [c["pairs"] for c in manifest["chunks"]] == [16, 16, 8]
    pairs, on_disk, graph = load_pairs(tmp_path / "d")
    assert on_disk == manifest and len(graph) == len(GRAPH)
    assert pairs.images.shape == (40, 72, 72) and pairs.images.dtype == np.uint8
    assert np.array_equal(pairs.images, np.stack([quantize(s[0], 0.12) for s in seen]))
    stored = zip(pairs.structures, pairs.flags, strict=True)
    assert [AbstractState(int(s), bool(f)) for s, f in stored] == [s[1] for s in seen]
    assert pairs.scenes.tolist() == [s[2] for s in seen]
    assert np.array_equal(pairs.margins, np.array([s[3] for s in seen], np.float32))
    assert [RULES[r] if r >= 0 else "" for r in pairs.rules] == [s[4] for s in seen]
    assert manifest["format"] == 3 and (pairs.margins > 0).all()
    assert np.array_equal(pairs.rules == -1, np.isinf(pairs.margins))  # -1: no test ran
    with pytest.raises(FileExistsError):
        collect(tmp_path / "d", GRAPH, 5, CollectOptions())


# --- the chunk format --------------------------------------------------------------------------


def _pairs(n: int) -> Pairs:
    rng = np.random.default_rng(4)
    return Pairs(
        rng.integers(0, 256, (n, 72, 72), dtype=np.uint8),
        rng.integers(0, 16, n).astype(np.int16),
        rng.random(n) < 0.2,
        np.arange(n, dtype=np.int32) // 3,
        rng.uniform(0.0, 0.01, n).astype(np.float32),
        rng.integers(-1, len(RULES), n).astype(np.int8),
    )


def test_chunk_round_trip(tmp_path: Path) -> None:
    pairs = _pairs(7)
    write_chunk(tmp_path / "pairs-00000.npz", pairs)
    back = read_chunk(tmp_path / "pairs-00000.npz", 7, len(GRAPH))
    for name in ("images", "structures", "flags", "scenes", "margins", "rules"):
        assert np.array_equal(getattr(back, name), getattr(pairs, name))
        assert getattr(back, name).dtype == getattr(pairs, name).dtype


def test_folders_of_the_formats_before_rules_are_refused(tmp_path: Path) -> None:
    collect(tmp_path, GRAPH, 6, CollectOptions(max_height=1))
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    for old in (1, 2):
        (tmp_path / MANIFEST).write_text(json.dumps({**manifest, "format": old}))
        with pytest.raises(DataError, match="not a gspl-abstraction-pairs manifest of format 3"):
            load_pairs(tmp_path)


@pytest.mark.parametrize(
    ("field", "bad", "message"),
    [
        ("images", np.zeros((7, 72, 71), np.uint8), "images is uint8 \\(7, 72, 71\\)"),
        ("images", np.zeros((7, 72, 72), np.float32), "images is float32"),
        ("structures", np.zeros(7, np.int64), "structures is int64"),
        ("flags", np.zeros(8, np.bool_), "flags is bool \\(8,\\)"),
        ("scenes", np.array([None] * 7, dtype=object), "scenes is object"),
        ("structures", np.full(7, 999, np.int16), "structures outside"),
        ("margins", np.full(7, np.nan, np.float32), "margins must be >= 0"),
        ("rules", np.full(7, len(RULES), np.int8), f"rules outside -1..{len(RULES) - 1}"),
        ("rules", np.zeros(7, np.int16), "rules is int16"),
    ],
)
def test_a_tampered_chunk_is_refused(tmp_path: Path, field: str, bad: np.ndarray, message: str):
    names = ("images", "structures", "flags", "scenes", "margins", "rules")
    arrays = {n: getattr(_pairs(7), n) for n in names}
    arrays[field] = bad
    path = tmp_path / "pairs-00000.npz"
    np.savez_compressed(path, **arrays)
    with pytest.raises(DataError, match=message):
        read_chunk(path, 7, len(GRAPH))


def test_a_bad_manifest_is_refused(tmp_path: Path) -> None:
    collect(tmp_path, GRAPH, 6, CollectOptions(max_height=1))
    good = json.loads((tmp_path / MANIFEST).read_text())
    edits = {
        "image range": ({"image": {**good["image"], "max_m": 0.2}}, "image"),
        "path in a chunk name": ({"chunks": [{"file": "../pairs-00000.npz", "pairs": 6}]}, "chunk"),
        "count": ({"pairs": 7}, "sum over its chunks"),
        "graph": ({"structures": 10}, "structures"),
        "side-view rays": ({"side_supersample": 0}, "side_supersample must be an integer"),
        "side-view rays, too many": ({"side_supersample": 10**5}, "in 1..16, got 100000"),
        "side-view rays, not an integer": ({"side_supersample": "4"}, "got '4'"),
        "format": ({"format": True}, "manifest of format 3"),
    }
    for edit, match in edits.values():
        (tmp_path / MANIFEST).write_text(json.dumps({**good, **edit}))
        with pytest.raises(DataError, match=match):
            load_pairs(tmp_path)
    (tmp_path / MANIFEST).write_text(
        json.dumps({**good, "chunks": [{**good["chunks"][0], "pairs": 5}], "pairs": 5})
    )
    with pytest.raises(DataError, match=r"\(5, 72, 72\)"):
        load_pairs(tmp_path)


def test_accuracy_is_reported_by_distance_from_a_rule_boundary() -> None:
    pairs = _pairs(6)
    pairs.margins[:] = np.array([0.0002, 0.0004, 0.0015, 0.003, 0.008, np.inf], np.float32)
    right = np.array([False, True, False, True, True, True])
    report = margin_report(right, pairs)
    bins = report["per_margin"]
    assert list(bins) == ["0-0.5 mm", "0.5-1 mm", "1-2 mm", "2-5 mm", "5+ mm"]
    assert [(b["pairs"], b["accuracy"]) for b in bins.values()] == [
        (2, 0.5),
        (0, None),
        (1, 0.0),
        (1, 1.0),
        (2, 1.0),
    ]
    assert report["margin_at_least"]["1 mm"] == {"pairs": 4, "accuracy": 0.75}
    assert report["margin_at_least"]["2 mm"] == {"pairs": 3, "accuracy": 1.0}
    side, layer = RULES.index("side"), RULES.index("layer")
    pairs.rules[:] = [side, layer, side, -1, layer, layer]
    by_rule = rule_report(right, pairs)
    assert by_rule == {
        "layer": {"pairs": 3, "accuracy": 1.0, "near": {"pairs": 1, "accuracy": 1.0}},
        "side": {"pairs": 2, "accuracy": 0.0, "near": {"pairs": 2, "accuracy": 0.0}},
    }
    pairs.rules[:] = -1  # no test ran
    assert rule_report(right, pairs) == {}


def test_accuracy_is_reported_for_unflagged_and_flagged_states_apart() -> None:
    pairs = _pairs(6)
    pairs.flags[:] = [False, False, False, False, True, True]
    pairs.margins[:] = np.array([0.0003, 0.003, 0.004, 0.008, 0.009, 0.006], np.float32)
    structures = pairs.structures.astype(np.int64)
    structures[[0, 4, 5]] += 1  # wrong: one unflagged state within 2 mm, both flagged ones
    report = accuracy_report(GRAPH, pairs, structures, pairs.flags.copy())
    assert report["unflagged"] == {"pairs": 4, "accuracy": 0.75}
    assert report["flagged"] == {"pairs": 2, "accuracy": 0.0}
    assert report["unflagged_margin_at_least"]["2 mm"] == {"pairs": 3, "accuracy": 1.0}
    assert report["margin_at_least"]["2 mm"] == {"pairs": 5, "accuracy": 0.6}


# --- augmentation ------------------------------------------------------------------------------


def test_perlin_noise_has_peak_magnitude_and_is_smooth() -> None:
    g = torch.Generator().manual_seed(0)
    noise = perlin_noise(16, (72, 72), g)
    assert torch.allclose(noise.abs().amax(dim=(1, 2)), torch.full((16,), 0.05))
    assert noise.mean().abs() < 0.01
    assert (noise[:, 1:] - noise[:, :-1]).abs().max() < 0.02  # white noise would jump ~0.1
    assert perlin_noise(2, (90, 90), g, magnitude=0.002).abs().max() <= 0.002 + 1e-7


def _gradient_noise_at(angles: torch.Tensor, y: float, x: float) -> float:
    """Perlin noise at lattice coordinates (y, x), one pixel at a time: the faded blend of
    the dot products of the four corners' unit gradients with the offsets from them."""
    i, j = int(y), int(x)

    def dot(di: int, dj: int) -> float:
        a = float(angles[i + di, j + dj])
        return math.cos(a) * (y - i - di) + math.sin(a) * (x - j - dj)

    def fade(t: float) -> float:
        return t * t * t * (t * (t * 6 - 15) + 10)

    u, v = fade(y - i), fade(x - j)
    top = dot(0, 0) + v * (dot(0, 1) - dot(0, 0))
    bottom = dot(1, 0) + v * (dot(1, 1) - dot(1, 0))
    return top + u * (bottom - top)


def test_perlin_noise_is_the_gradient_noise_of_its_lattice_at_every_pixel() -> None:
    count, (h, w), cells = 3, (10, 12), 2
    noise = perlin_noise(
        count, (h, w), torch.Generator().manual_seed(7), magnitude=1.0, cells=cells
    )
    g = torch.Generator().manual_seed(7)  # the same draw: one angle per lattice corner
    angles = 2 * math.pi * torch.rand((count, cells + 1, cells + 1), generator=g)
    for k in range(count):
        raw = np.array(
            [
                [_gradient_noise_at(angles[k], r * cells / h, c * cells / w) for c in range(w)]
                for r in range(h)
            ]
        )
        np.testing.assert_allclose(noise[k].numpy(), raw / np.abs(raw).max(), atol=1e-5)


def test_blur_sigma_is_drawn_from_half_to_one_pixel() -> None:
    impulses = torch.zeros(64, 1, 21, 21)
    impulses[:, 0, 10, 10] = 1.0
    blurred = augment(impulses, torch.Generator().manual_seed(1), magnitude=0.0)
    offsets = (torch.arange(21.0) - 10) ** 2
    sigmas = ((blurred[:, 0].sum(dim=1) * offsets).sum(dim=1)).sqrt()  # unit mass
    assert torch.allclose(blurred.sum(dim=(1, 2, 3)), torch.ones(64), atol=1e-5)
    assert sigmas.min() >= 0.45 and sigmas.max() <= 1.0  # a sampled 0.5 spreads as 0.46
    assert sigmas.min() < 0.6 and sigmas.max() > 0.9


def test_heightmap_augmenter_is_off_by_default_and_seeded_by_step() -> None:
    hm = torch.full((4, 1, 90, 90), 0.5 * HM_MAX)  # flat: the blur alone changes nothing
    batch = TensorBatch(hm, *([torch.zeros(1)] * 6), hm.clone(), *([torch.zeros(1)] * 3))
    assert batch_augmenter(False, HM_MAX, 0)(batch, 5) is batch
    on = batch_augmenter(True, HM_MAX, 0)
    a, b, c = on(batch, 5), on(batch, 5), on(batch, 6)
    assert torch.equal(a.heightmap, b.heightmap) and not torch.equal(a.heightmap, c.heightmap)
    assert not torch.equal(a.heightmap, a.next_heightmap)
    assert torch.equal(a.in_hand, batch.in_hand) and torch.equal(batch.heightmap, hm)
    assert 0.5 * 0.05 * HM_MAX < (a.heightmap - hm).abs().max() <= 0.05 * HM_MAX + 1e-7


# --- the classifier ----------------------------------------------------------------------------


def test_classifier_learns_lambda1_side_views(tmp_path: Path) -> None:
    collect(tmp_path / "d", GRAPH, 360, CollectOptions(max_height=1, wrong_place_prob=0.0, seed=5))
    pairs, _, graph = load_pairs(tmp_path / "d")
    options = TrainOptions(
        epochs=20, batch_size=16, held_out=0.25, width=8, augment=False, lr_schedule="constant"
    )
    model, history = train_classifier(pairs, graph, options, torch.device("cpu"))
    assert history[0].held_out_accuracy < 0.9 and history[-1].held_out_accuracy >= 0.95
    held = held_out_mask(pairs.scenes, 0.25, 0)
    assert set(pairs.scenes[held]).isdisjoint(pairs.scenes[~held])
    save_classifier(tmp_path / "c.pt", model, {"note": "test"})
    back, meta = load_classifier(tmp_path / "c.pt", torch.device("cpu"), len(graph))
    assert meta == {"note": "test"}
    with pytest.raises(ValueError, match=f"classifies {len(graph)} structures, the graph has"):
        load_classifier(tmp_path / "c.pt", torch.device("cpu"), len(graph) + 6)
    x = torch.rand(3, 1, 72, 72)
    assert all(torch.equal(p, q) for p, q in zip(model.eval()(x), back(x), strict=True))
    save_classifier(tmp_path / "big.pt", model, {"side_supersample": 10**5})
    with pytest.raises(ValueError, match="big.pt: side_supersample must be an integer in 1..16"):
        load_classifier(tmp_path / "big.pt", torch.device("cpu"))
    torch.save({"kind": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a gspl-abstraction-classifier"):
        load_classifier(tmp_path / "other.pt", torch.device("cpu"))


def test_a_checkpoint_with_a_retired_net_option_on_is_refused(tmp_path: Path) -> None:
    model = SideViewNet(len(GRAPH), width=4)
    convs = [f"trunk.{i}.{p}" for i in range(0, 12, 2) for p in ("weight", "bias")]
    heads = [
        f"{h}.{p}" for h in ("trunk.13", "structure_head", "flag_head") for p in ("weight", "bias")
    ]
    assert list(model.state_dict()) == convs + heads
    _, payload = round_trip(model, tmp_path / "c.pt")
    off = {**payload, **RETIRED}  # as written when the options existed, all off
    torch.save(off, tmp_path / "off.pt")
    assert load_classifier(tmp_path / "off.pt", torch.device("cpu"))[0].width == 4
    for name, on in (("batch_norm", True), ("layer_head", [5, 5]), ("depth_octaves", 4)):
        torch.save({**off, name: on}, tmp_path / "on.pt")
        with pytest.raises(ValueError, match=f"on.pt: a net with {name} .*, an option retired"):
            load_classifier(tmp_path / "on.pt", torch.device("cpu"))


def test_a_train_fraction_trains_on_whole_scenes_of_the_rest_and_keeps_the_held_out_ones() -> None:
    scenes = np.repeat(np.arange(40), 3)
    held = held_out_mask(scenes, 0.25, 0)
    whole, held_back = scene_split(scenes, TrainOptions(held_out=0.25))
    assert np.array_equal(whole, ~held) and np.array_equal(held_back, held)
    fractions = (0.001, 0.2, 0.5, 0.8)
    splits = [scene_split(scenes, TrainOptions(held_out=0.25, train_fraction=f)) for f in fractions]
    assert all(np.array_equal(test, held) for _, test in splits)
    shares = [train for train, _ in splits]
    assert [len(np.unique(scenes[m])) for m in shares] == [1, 6, 15, 24]
    assert all(m.sum() == 3 * len(np.unique(scenes[m])) and not (m & held).any() for m in shares)
    assert all(not (a & ~b).any() for a, b in zip(shares, shares[1:], strict=False))  # nested
    with pytest.raises(ValueError, match=r"train_fraction must be in \(0, 1\], got 0.0"):
        TrainOptions(train_fraction=0.0)


def test_the_cosine_schedule_falls_to_zero_over_the_run_and_constant_keeps_the_rate() -> None:
    def rates(kind: str) -> list[float]:
        optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=0.01)
        schedule = lr_schedule(optimizer, kind, total_batches=10)  # type: ignore[arg-type]
        seen = []
        for _ in range(10):
            optimizer.step()
            schedule.step()
            seen.append(optimizer.param_groups[0]["lr"])
        return seen

    cosine = rates("cosine")
    assert cosine[4] == pytest.approx(0.005) and cosine[-1] == pytest.approx(0.0, abs=1e-12)
    assert all(a > b for a, b in zip(cosine, cosine[1:], strict=False))
    assert rates("constant") == [0.01] * 10
    with pytest.raises(ValueError, match="lr_schedule must be one of cosine, constant"):
        TrainOptions(lr_schedule="step")  # type: ignore[arg-type]


def test_cli_collect_train_eval(tmp_path: Path) -> None:
    from services.cli.main import app

    runner = CliRunner()
    data, ckpt = tmp_path / "d", tmp_path / "c.pt"
    args = ["abstraction", "collect", "--out", str(data), "--pairs", "48", "--max-height", "1"]
    assert runner.invoke(app, args).exit_code == 0
    args = ["abstraction", "train", "--data", str(data), "--out", str(ckpt), "--epochs", "1"]
    result = runner.invoke(
        app,
        [
            *args,
            "--width",
            "4",
            "--held-out",
            "0.3",
            "--device",
            "cpu",
            "--lr-schedule",
            "constant",
        ],
    )
    assert result.exit_code == 0, result.output
    model, meta = load_classifier(ckpt, torch.device("cpu"))
    assert meta["options"]["lr_schedule"] == "constant" and model.width == 4
    for retired in ("--mirror", "--batch-norm", "--layer-head", "--height-balance"):
        assert runner.invoke(app, [*args, retired]).exit_code == 2
    result = runner.invoke(app, [*args, "--train-fraction", "0", "--device", "cpu"])
    assert result.exit_code == 2 and "train_fraction must be in (0, 1], got 0.0" in result.output
    one = tmp_path / "one-scene"
    args1 = ["abstraction", "collect", "--out", str(one), "--pairs", "2", "--max-height", "1"]
    assert runner.invoke(app, args1).exit_code == 0
    args1 = ["abstraction", "train", "--data", str(one), "--out", str(tmp_path / "x.pt")]
    result = runner.invoke(app, [*args1, "--held-out", "0.6", "--device", "cpu"])
    assert result.exit_code == 2 and "no training pairs outside the held-out" in result.output
    assert not (tmp_path / "x.pt").exists()
    args = ["abstraction", "eval", "--data", str(data), "--ckpt", str(ckpt), "--noise"]
    result = runner.invoke(app, [*args, "--device", "cpu", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output.strip().splitlines()[-1])
    assert report["split"] == "held-out" and report["noise"] is True
    assert sum(r["pairs"] for r in report["per_height"].values()) == report["pairs"]
    assert (tmp_path / "c-eval-noise.png").stat().st_size > 0
    for out, written in (("p0.5", "p0.5.json"), ("r.json", "r.json")):  # a stem keeps its dots
        args = ["abstraction", "eval", "--data", str(data), "--ckpt", str(ckpt), "--device", "cpu"]
        assert runner.invoke(app, [*args, "--out", str(tmp_path / out)]).exit_code == 0
        assert json.loads((tmp_path / written).read_text())["split"] == "held-out"
    bad = runner.invoke(app, ["abstraction", "eval", "--data", str(tmp_path), "--ckpt", str(ckpt)])
    assert bad.exit_code == 2 and "not a data folder" in bad.output
    one_ray = tmp_path / "d1"
    args = ["abstraction", "collect", "--out", str(one_ray), "--pairs", "8", "--max-height", "1"]
    assert runner.invoke(app, [*args, "--side-supersample", "1"]).exit_code == 0
    bad = runner.invoke(app, ["abstraction", "eval", "--data", str(one_ray), "--ckpt", str(ckpt)])
    assert bad.exit_code == 2
    assert "side views of 4 rays per pixel side, the data has 1" in bad.output


def test_augment_prob_leaves_the_rest_of_a_batch_clean() -> None:
    from services.abstraction.train import augment_some

    images = torch.rand(64, 1, 72, 72)
    all_of_them = augment_some(images, torch.Generator().manual_seed(5), 1.0)
    assert torch.equal(all_of_them, augment(images, torch.Generator().manual_seed(5)))
    some = augment_some(images, torch.Generator().manual_seed(5), 0.5)
    clean = (some == images).flatten(1).all(1)
    assert 16 <= int(clean.sum()) <= 48  # about half, seeded
    assert torch.equal(some[~clean], all_of_them[~clean])  # the others as augmented
    with pytest.raises(ValueError, match=r"augment_prob must be in \(0, 1\]"):
        TrainOptions(augment_prob=0.0)
