"""The synthetic route: the embedded default dataset, generated procedurally (no download).

A street world is rendered in perspective as a car drives along a ~1-3 km route, six times as
in Brisbane-Event-VPR (daytime, sunset1, sunset2, sunrise, morning, night), by a consumer
camera (640 x 480), the DAVIS346 APS (346 x 260) and a DVS model over 1 kHz sub-frames; the
result is written in the dataset format (``docs/dataset-format.md``). See
``docs/simulator.md`` for the models, presets and timings.

>>> from evpr.datasets.simulate import simulate
>>> simulate("data/tiny", preset="tiny", seed=0)   # doctest: +SKIP
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from evpr.core.errors import DatasetError, is_int_at_least

log = logging.getLogger(__name__)

__all__ = ["PRESETS", "Preset", "simulate"]


@dataclass(frozen=True)
class Preset:
    """Size of a generated dataset.

    Attributes:
        places: places along the route (samples per traverse).
        spacing_m: distance between consecutive places.
        traverses: traverse names (see :data:`evpr.datasets.simulate.route.TRAVERSES`).
        test_min_m: minimum length of the test stretch (>= 1 km for a chance level < 10 %).
        val_frac: fraction of the places in the validation stretch.
        gap_m: route left without places between two splits (> the 35 m radius).
        vehicles: moving vehicles on the road.
    """

    places: int
    spacing_m: float
    traverses: tuple[str, ...]
    test_min_m: float
    val_frac: float = 0.1
    gap_m: float = 40.0
    vehicles: bool = True


ALL_TRAVERSES = ("daytime", "sunset1", "sunset2", "sunrise", "morning", "night")
PRESETS: dict[str, Preset] = {
    # 3.2 km, 304 places per traverse: train 174, val 30, test 100 = 1 km (chance@1 ~ 7 %)
    "demo": Preset(places=304, spacing_m=10.0, traverses=ALL_TRAVERSES, test_min_m=1000.0),
    # for tests: ~0.7 km, 55 places: train 10, val 5, test 40 (chance@1 ~ 17 %)
    "tiny": Preset(
        places=55,
        spacing_m=10.0,
        traverses=("daytime", "night"),
        test_min_m=400.0,
        val_frac=0.09,
        vehicles=False,
    ),
}


def simulate(
    out: str | Path,
    *,
    preset: str = "demo",
    places: int | None = None,
    traverses: list[str] | None = None,
    seed: int = 0,
    overwrite: bool = False,
    workers: int | None = None,
    randomise: str = "none",
) -> Path:
    """Generate the synthetic route into ``out`` (a dataset directory); returns ``out``.

    Args:
        out: dataset directory to create (built in ``<out>.tmp-<pid>``, renamed at the end).
        preset: ``demo`` or ``tiny`` (:data:`PRESETS`).
        places: override the preset's number of places (samples per traverse).
        traverses: override the preset's traverses (names of Brisbane-Event-VPR traverses).
        seed: everything is deterministic for a seed.
        overwrite: replace an existing dataset; otherwise an existing one is kept (skipped).
        workers: processes (default: the CPUs available).
        randomise: domain randomisation, a preset of
            :data:`~evpr.datasets.simulate.randomise.RANDOMISATIONS` (``none``: today's look,
            byte for byte; ``sensors``: the DVS and the cameras drawn per route; ``fleet``: the
            same, but the DVS drawn per traverse; ``scene``: the street grammar and materials
            per route, the light per traverse; ``full``: ``sensors`` and ``scene``).

    Raises:
        DatasetError: unknown preset, traverse or randomisation, too few places, a negative
            seed, fewer than one worker.
    """
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.randomise import draw, randomisation
    from evpr.datasets.simulate.worldgen import build_world
    from evpr.datasets.writer import DatasetWriter

    out = Path(out)
    p, trav = _checked(preset, seed, workers, traverses)
    rand = randomisation(randomise)
    n_places = int(places) if places is not None else p.places
    if (out / "dataset.json").is_file() and not overwrite:
        log.info("%s exists: skipped (pass overwrite=True / --overwrite to regenerate)", out)
        return out
    try:
        layout = R.plan_places(n_places, p.spacing_m, p.test_min_m, p.val_frac, p.gap_m)
    except ValueError as exc:
        raise DatasetError(f"--places {n_places}: {exc}") from None
    t_start = time.perf_counter()
    look = draw(rand, seed, trav)
    world = build_world(layout.length_m, seed, look.scene, look.district_ranges)
    route = R.Route(layout.length_m, seed)
    cfg = G.RenderConfig(seed=seed, traverses=trav, vehicles=p.vehicles, look=look)
    tasks = [(t, i, float(s)) for t in trav for i, s in enumerate(layout.s)]
    provenance = _provenance(preset, seed, n_places, p, layout, trav, cfg)
    if rand.knobs():  # a plain route's dataset.json is unchanged
        provenance["randomisation"] = {**rand.to_dict(), "drawn": dict(look.drawn)}
    if world.district_scenes:  # a city: each district's own draw, where it lies
        provenance["randomisation"]["drawn"]["scene_by_district"] = _by_district(world)
    split = {
        "method": "contiguous stretches along the route",
        "segments_m": {k: [round(a, 1), round(b, 1)] for k, (a, b) in layout.segments.items()},
        "gap_m": p.gap_m,
        "spacing_m": p.spacing_m,
    }
    from tqdm import tqdm

    exts = (".jpg", ".png")  # images are encoded in the workers, the parent writes the bytes
    with DatasetWriter(
        out, f"synthetic-{preset}", G.SENSOR, (look.rgb.width, look.rgb.height), provenance,
        split=split, overwrite=overwrite, rgb_ext=exts[0], aps_ext=exts[1],
    ) as w:  # fmt: skip
        bar = tqdm(total=len(tasks), desc="simulate", unit="sample", disable=len(tasks) < 50)
        for (name, i, _), res in zip(
            tasks, G.render_all(world, route, cfg, tasks, workers, encode=exts), strict=True
        ):
            tw = w.traverse(name)
            tw.append_events(res["events"])
            tw.add_sample(
                res["t_us"], res["lat"], res["lon"], res["rgb"], res["aps"], str(layout.split[i])
            )
            bar.update(1)
        bar.close()
    log.info(
        "simulated %d samples (%d traverses) in %.1f s -> %s", len(tasks), len(trav),
        time.perf_counter() - t_start, out,
    )  # fmt: skip
    return out


def _checked(
    preset: str, seed: int, workers: int | None, traverses: list[str] | None
) -> tuple[Preset, tuple[str, ...]]:
    """(the preset, the traverses to render) of :func:`simulate`'s arguments, checked."""
    from evpr.datasets.simulate import route as R

    if preset not in PRESETS:
        raise DatasetError(f"unknown simulator preset {preset!r} (have: {', '.join(PRESETS)})")
    p = PRESETS[preset]
    if not is_int_at_least(seed, 0):
        raise DatasetError(f"--seed {seed!r}: expected a non-negative integer")
    if workers is not None and not is_int_at_least(workers, 1):
        raise DatasetError(f"--workers {workers!r}: expected at least 1")
    trav = tuple(traverses) if traverses else p.traverses
    bad = [t for t in trav if t not in R.TRAVERSES]
    if bad or not trav:
        raise DatasetError(f"unknown traverse(s) {bad} (have: {', '.join(R.TRAVERSES)})")
    if len(set(trav)) != len(trav):
        raise DatasetError(f"traverses listed twice: {list(trav)}")
    return p, trav


def _provenance(
    preset: str, seed: int, n_places: int, p: Preset, layout, trav: tuple[str, ...], cfg
) -> dict:
    """``dataset.json``'s provenance of a generated route (``layout``: its places, ``trav``:
    its traverses, ``cfg``: the :class:`~evpr.datasets.simulate.generate.RenderConfig`)."""
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.scene import SceneStyle

    look = cfg.look
    return {
        "source": "synthetic",
        "synthetic": True,
        "generator": "evpr.datasets.simulate",
        "description": (
            "Procedurally generated street route, rendered; NOT real recordings. Its structure "
            "mirrors Brisbane-Event-VPR (6 traverses of one route under changing illumination, "
            "DAVIS346 events + APS frames + consumer-camera frames + GPS) so that the pipeline "
            "can be trained and evaluated offline. See docs/simulator.md."
        ),
        "preset": preset,
        "seed": seed,
        "places": n_places,
        "spacing_m": p.spacing_m,
        "route_length_m": round(layout.length_m, 1),
        "scenarios": {t: asdict(G.scenario_of(t, look)) for t in trav},
        "traverses": {t: asdict(R.TRAVERSES[t]) for t in trav},
        "dvs": asdict(cfg.dvs),
        "dvs_rate_hz": cfg.dvs_rate_hz,
        "events": (
            f"simulated only around each sample: from {(G.WINDOW_US + cfg.margin_us) / 1000:g} ms "
            "before the sample time to it (the 25 ms window plus a margin)"
        ),
        "cameras": {"rgb": _camera(look.rgb), "aps": _camera(look.aps)},
        **(
            {"dvs_by_traverse": {t: asdict(c) for t, c in look.dvs_by_traverse.items()}}
            if look.dvs_by_traverse
            else {}
        ),
        **({"scene": asdict(look.scene)} if look.scene != SceneStyle() else {}),
    }


def _by_district(world) -> list[dict]:
    """A city's districts for the provenance: where each lies, its kind, and the district
    knobs drawn for it."""
    from evpr.datasets.simulate.scene import DISTRICT_KNOBS

    return [
        {"s_m": [round(a, 1), round(b, 1)], "kind": kind,
         **{k: getattr(world.scene_of(i), k) for k in DISTRICT_KNOBS}}
        for i, (a, b, kind) in enumerate(world.districts)
    ]  # fmt: skip


def _camera(spec) -> dict:
    """A camera spec for the provenance: the randomisation knobs only where they are set
    (a plain route's provenance is the one it had before them)."""
    d = asdict(spec)
    knobs = {"wb": [1.0, 1.0, 1.0], "blur_px": 0.0, "k1": 0.0, "jpeg_quality": None}
    for k, plain in knobs.items():
        if d[k] == plain or (k == "wb" and list(d[k]) == plain):
            del d[k]
    return d
