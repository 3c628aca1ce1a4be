"""Which runtime (backend, precision) serves a MODEL_DIR: measured, gated, recorded.

``auto`` picks the fastest runtime for the event branch at batch 1 (a query) among those that
pass the gate:

- ONNX Runtime fp32 is the reference and always passes.
- Any other runtime passes when its Recall@1 (35 m) on the export's recall queries is less than
  :data:`MAX_RECALL_DROP` below the reference's (``model.json`` ``runtime.candidates[*]``,
  measured by ``evpr export --dataset``), and, on the dataset's inputs, every descriptor has a
  cosine of at least :data:`MIN_COSINE` with the reference's (a small recall set can miss a
  broken runtime). A load on another CPU measures on the export's real inputs
  (``check_inputs.npz``), held to the same cosine: int8 kernels differ between CPUs (OpenVINO's
  int8 broke the descriptors on an AVX2-only CPU and agreed on a VNNI one, docs/runtime.md).
  Random inputs, the fallback of a model directory without them, are not held to the cosine:
  int8 scales fit real inputs, and random ones say little about them.
- A runtime whose Recall@1 was never measured (the export machine lacked OpenVINO or bf16)
  passes only if it reads the fp32 graphs and its descriptors stay within
  :data:`MAX_UNMEASURED_REL` (max relative error) of the reference; int8 never passes unmeasured.

``evpr export`` records the table and the choice in ``model.json`` with the CPU it ran on
(:func:`evpr.runtime.backends.cpu_fingerprint`). A load on the same CPU and thread count takes
the recorded figures; any other CPU re-measures latency and parity at load (a few seconds for
the ``paper`` preset, on the export's real inputs where it saved them) and re-applies the gate
with the recorded Recall@1 changes.
"""

from __future__ import annotations

import io
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import ModelError
from evpr.core.hashing import sha256_bytes
from evpr.runtime.backends import (
    BACKENDS,
    CHECK_INPUTS,
    FP32_FILES,
    INT8_FILES,
    PRECISIONS,
    available_precisions,
    cpu_fingerprint,
    graphs_of,
    open_runner,
)

log = logging.getLogger(__name__)

MAX_RECALL_DROP = 0.01  # Recall@1 (fp32 ONNX Runtime) - Recall@1 (runtime) must stay below this
MIN_COSINE = 0.98  # descriptors on the dataset's inputs: every one this close to the reference's
MAX_UNMEASURED_REL = 0.01  # max relative error admitting an fp32-graph runtime without Recall@1
TIE = 0.10  # latencies within 10 % count as equal; the earlier runtime in PREFERENCE wins
OUTPUTS = ("retrieval", "classification")


@dataclass(frozen=True, order=True)
class Runtime:
    """A backend and a precision, e.g. ``Runtime("openvino", "bf16")``."""

    backend: str
    precision: str

    @property
    def key(self) -> str:
        return f"{self.backend}/{self.precision}"

    @property
    def graphs(self) -> str:
        return graphs_of(self.precision)

    @classmethod
    def parse(cls, d: dict[str, Any]) -> Runtime:
        return cls(str(d["backend"]), str(d["precision"]))


REFERENCE = Runtime("onnxruntime", "fp32")
PREFERENCE = (  # tie-break: exact before approximate, the always-present backend first
    REFERENCE,
    Runtime("openvino", "fp32"),
    Runtime("openvino", "bf16"),
    Runtime("onnxruntime", "int8"),
    Runtime("openvino", "int8"),
)


def runtimes_here(
    meta: dict[str, Any],
    model_dir: Path,
    backend: str = "auto",
    precision: str = "auto",
    graphs: str | None = None,
) -> list[Runtime]:
    """The runtimes this machine can run for ``model_dir``, filtered by the requested backend,
    precision and graph family (``"fp32"``/``"int8"``), in :data:`PREFERENCE` order."""
    have_int8 = bool(meta.get("quantized")) and all(
        n in meta.get("files", {}) and (Path(model_dir) / n).is_file() for n in INT8_FILES.values()
    )
    out = []
    for rt in PREFERENCE:
        if backend not in ("auto", rt.backend) or precision not in ("auto", rt.precision):
            continue
        if graphs is not None and rt.graphs != graphs:
            continue
        if rt.precision == "int8" and not have_int8:
            continue
        if rt.precision in available_precisions(rt.backend):
            out.append(rt)
    return out


def check_request(backend: str, precision: str) -> None:
    """ModelError naming the problem when ``backend``/``precision`` are not valid choices."""
    if backend != "auto" and backend not in BACKENDS:
        raise ModelError(f"backend must be auto, {', '.join(BACKENDS)}; got {backend!r}")
    if precision != "auto" and precision not in PRECISIONS:
        raise ModelError(f"precision must be auto, {', '.join(PRECISIONS)}; got {precision!r}")


def _median_ms(fn, min_runs: int = 3, max_runs: int = 15, budget_s: float = 0.5) -> float:
    """Median milliseconds of ``fn`` after one warm-up call: at least ``min_runs`` runs, more
    while ``budget_s`` lasts, at most ``max_runs``."""
    fn()  # warm-up (OpenVINO and ONNX Runtime allocate on the first run)
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_runs or (
        len(times) < max_runs and time.perf_counter() - start < budget_s
    ):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _agreement(got: list[np.ndarray], ref: list[np.ndarray]) -> tuple[float, float]:
    """(max relative error, min cosine) over both outputs of every input."""
    max_rel, min_cos = 0.0, 1.0
    for a, b in zip(got, ref, strict=True):
        a, b = a.astype(np.float64), b.astype(np.float64)
        max_rel = max(max_rel, float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)))
        norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
        cos = (a * b).sum(1) / np.maximum(norms, 1e-12)
        min_cos = min(min_cos, float(cos.min()))
    return max_rel, min_cos


def measure(
    model_dir: Path,
    meta: dict[str, Any],
    runtimes: list[Runtime],
    event_inputs: np.ndarray,
    image_inputs: np.ndarray,
    threads: int | None = None,
    budget_s: float = 0.5,
    max_rounds: int = 15,
    inputs: str = "synthetic",
) -> list[dict[str, Any]]:
    """Latency and agreement with :data:`REFERENCE` of each runtime on the given inputs.

    One runtime is loaded at a time and released before the next (worker threads of a loaded
    backend, spinning or waking, slowed the others by up to 2x when all were loaded at once);
    each gets ``budget_s / len(runtimes)`` seconds of event-branch runs (3 to ``max_rounds``)
    and half that of image-branch runs (2 to 5).

    Args:
        event_inputs: preprocessed event frames float32 (N,1,H,W); the first times a query.
        image_inputs: preprocessed images float32 (M,3,H,W); all of them time a batch.
        inputs: ``"dataset"`` (real inputs: the gate checks the cosine) or ``"synthetic"``.

    Returns:
        One row per runtime: ``backend, precision, event_ms`` (batch 1, median),
        ``image_ms_per_image``, ``max_rel``, ``min_cosine`` (both branches, both outputs).
    """
    import gc

    order = [REFERENCE, *[r for r in runtimes if r != REFERENCE]]
    share = budget_s / len(order)
    ref: list[np.ndarray] = []
    rows = []
    for rt in order:
        files = INT8_FILES if rt.precision == "int8" else FP32_FILES
        got: list[np.ndarray] = []
        row: dict[str, Any] = {"backend": rt.backend, "precision": rt.precision, "inputs": inputs}
        for role, x in (("event", event_inputs), ("image", image_inputs)):
            path = Path(model_dir) / files[role]
            runner = open_runner(path, rt.backend, rt.precision, threads, ["CPUExecutionProvider"])
            name = runner.input_names[0]
            got += runner.run(list(OUTPUTS), {name: x})
            if role == "event":
                feed = {name: np.ascontiguousarray(x[:1])}
                ms = _median_ms(
                    lambda r=runner, f=feed: r.run(list(OUTPUTS), f), 3, max_rounds, share
                )
                row["event_ms"] = round(ms, 3)
            else:
                feed = {name: np.ascontiguousarray(x)}
                ms = _median_ms(lambda r=runner, f=feed: r.run(list(OUTPUTS), f), 2, 5, share / 2)
                row["image_ms_per_image"] = round(ms / len(x), 3)
            del runner, feed
            gc.collect()  # one runtime loaded at a time: idle worker threads of others never compete
        rel, cos = (0.0, 1.0) if rt == REFERENCE else _agreement(got, ref)
        if rt == REFERENCE:
            ref = got
        row["max_rel"], row["min_cosine"] = round(rel, 6), round(cos, 6)
        if rt in runtimes:
            rows.append(row)
    return rows


def admit(row: dict[str, Any]) -> tuple[bool, str]:
    """The gate (module docstring): (passes, why)."""
    rt = Runtime.parse(row)
    if rt == REFERENCE:
        return True, "reference"
    if row.get("inputs") == "dataset" and row.get("min_cosine", 1.0) < MIN_COSINE:
        return False, f"descriptor cosine {row['min_cosine']:.3f} < {MIN_COSINE} on the dataset"
    drop = row.get("recall_drop")
    if drop is not None:
        if drop < MAX_RECALL_DROP:
            return True, f"Recall@1 drop {drop:+.3f} < {MAX_RECALL_DROP}"
        return False, f"Recall@1 drop {drop:+.3f} >= {MAX_RECALL_DROP}"
    if rt.graphs == "int8":
        return False, "int8 without a measured Recall@1 (export with --dataset)"
    rel = row.get("max_rel")
    if rel is not None and rel <= MAX_UNMEASURED_REL:
        return True, f"Recall@1 not measured; max rel error {rel:.1e} <= {MAX_UNMEASURED_REL}"
    return False, f"Recall@1 not measured; max rel error {rel} > {MAX_UNMEASURED_REL}"


def choose(rows: list[dict[str, Any]]) -> Runtime:
    """The fastest admitted runtime by ``event_ms`` (ties within :data:`TIE`: PREFERENCE order).

    When no row passes the gate (only possible when the reference was filtered out, e.g. an
    index embedded with the int8 graphs), the first row in PREFERENCE order, with a warning.
    """
    ok = [r for r in rows if (r["admitted"] if "admitted" in r else admit(r)[0])]
    order = {rt: i for i, rt in enumerate(PREFERENCE)}
    if not ok:
        fallback = min((Runtime.parse(r) for r in rows), key=lambda rt: order.get(rt, 99))
        log.warning(
            "no runtime passes the gate (%s); using %s",
            "; ".join(f"{r['backend']}/{r['precision']}: {r.get('reason')}" for r in rows),
            fallback.key,
        )
        return fallback
    best = min(float(r["event_ms"]) for r in ok)
    near = [Runtime.parse(r) for r in ok if float(r["event_ms"]) <= best * (1 + TIE)]
    return min(near, key=lambda rt: order.get(rt, 99))


def gate(rows: list[dict[str, Any]], recall: dict[str, dict[str, Any]] | None = None) -> None:
    """Attach recorded Recall@1 figures (``{key: {"recall_at_1", "recall_drop"}}``) and each
    row's ``admitted``/``reason``, in place."""
    for row in rows:
        rec = (recall or {}).get(Runtime.parse(row).key) or {}
        for k in ("recall_at_1", "recall_drop"):
            if rec.get(k) is not None:
                row[k] = rec[k]
        row["admitted"], row["reason"] = admit(row)


def recorded_recall(meta: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Recall@1 figures ``model.json`` holds, by runtime key (also the legacy int8 report)."""
    out = {}
    for row in (meta.get("runtime") or {}).get("candidates") or []:
        if row.get("recall_drop") is not None:
            out[Runtime.parse(row).key] = row
    legacy = (meta.get("quantization") or {}).get("recall_at_1") or {}
    if legacy.get("drop") is not None and "onnxruntime/int8" not in out:
        out["onnxruntime/int8"] = {"recall_at_1": legacy.get("int8"), "recall_drop": legacy["drop"]}
    return out


def synthetic_inputs(
    spec: dict[str, Any], n_event: int = 2, n_image: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic random preprocessed inputs of the model's input sizes, for load-time checks."""
    from evpr.core.preprocess import preprocess_event_frames, preprocess_images

    rng = np.random.default_rng(0)
    ev, im = spec["event"], spec["image"]
    frames = rng.integers(0, 256, (n_event, int(ev["height"]), int(ev["width"])), dtype=np.uint8)
    images = rng.integers(0, 256, (n_image, int(im["height"]), int(im["width"]), 3), dtype=np.uint8)
    return preprocess_event_frames(frames, ev), preprocess_images(images, im)


def check_inputs(model_dir: Path, meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, str]:
    """The inputs of a load-time measurement: ``(event (N,1,H,W), image (M,3,H,W), kind)``.

    The export's real inputs (``check_inputs.npz``, kind ``"dataset"``: the gate holds every
    runtime's descriptors to :data:`MIN_COSINE` on them) when the model directory lists them
    and they match their sha256 and the preprocessing's input sizes; else
    :func:`synthetic_inputs` (kind ``"synthetic"``), with a warning when the file is listed but
    unusable.
    """
    spec = meta["preprocess"]
    want = (meta.get("files") or {}).get(CHECK_INPUTS)
    if want is not None:
        path = Path(model_dir) / CHECK_INPUTS
        ev_shape = (1, int(spec["event"]["height"]), int(spec["event"]["width"]))
        im_shape = (3, int(spec["image"]["height"]), int(spec["image"]["width"]))
        try:
            data = path.read_bytes()  # read once: hashed, then parsed
            if (got := sha256_bytes(data)) != want:
                raise ValueError(f"sha256 {got} != {want}")
            with np.load(io.BytesIO(data)) as z:
                ev, im = z["event"], z["image"]
            if ev.shape[1:] != ev_shape or im.shape[1:] != im_shape or not len(ev) or not len(im):
                raise ValueError(
                    f"shapes {ev.shape}, {im.shape}; the model takes {ev_shape}, {im_shape}"
                )
            return (
                np.ascontiguousarray(ev, dtype=np.float32),
                np.ascontiguousarray(im, dtype=np.float32),
                "dataset",
            )
        except Exception as exc:  # noqa: BLE001 - any unreadable file: fall back, and say so
            log.warning("%s unusable (%s): checking runtimes on random inputs", path, exc)
    ev, im = synthetic_inputs(spec)
    return ev, im, "synthetic"


#: measurements made at load in this process, by (model files, candidates, machine): a reload
#: (``POST /admin/reload``, an index update picked up by the watch) of the same models reuses
#: them instead of measuring again
_MEASURED: dict[str, list[dict[str, Any]]] = {}
_MEASURED_LOCK = threading.Lock()


def machine(threads: int | None) -> dict[str, Any]:
    """What a recorded measurement is valid for: this CPU and the inference thread count."""
    return {"cpu": cpu_fingerprint(), "threads": threads}


def resolve(
    meta: dict[str, Any],
    model_dir: Path,
    backend: str = "auto",
    precision: str = "auto",
    threads: int | None = None,
    on_gpu: bool = False,
    graphs: str | None = None,
) -> tuple[Runtime, dict[str, Any]]:
    """The runtime to load, and how it was chosen (``{"how": ..., "candidates": [...]}``).

    Args:
        backend, precision: ``auto`` or a fixed choice. A fixed precision with ``auto`` backend
            takes the first backend in :data:`PREFERENCE` that runs it (no measurement); only
            ``precision="auto"`` measures and gates.
        on_gpu: ONNX Runtime has a GPU provider first: fp32 on ONNX Runtime (int8 QDQ and
            OpenVINO speed up CPUs only).
        graphs: keep to one graph family (``"fp32"``/``"int8"``), e.g. the index's.

    Raises:
        ModelError: a bad or unavailable choice (names what is available).
    """
    check_request(backend, precision)
    if on_gpu and backend in ("auto", "onnxruntime"):
        rt = Runtime("onnxruntime", "fp32" if precision == "auto" else precision)
        if rt.precision == "bf16":
            raise ModelError("bf16 runs on OpenVINO (CPU) only")
        return rt, {"how": "gpu"}
    cands = runtimes_here(meta, model_dir, backend, precision, graphs)
    if not cands:
        have = [rt.key for rt in runtimes_here(meta, model_dir)]
        want = f"{backend}/{precision}" + (f" on the {graphs} graphs" if graphs else "")
        hint = " (export with --quantize for int8)" if precision == "int8" else ""
        raise ModelError(
            f"runtime {want} is not available here{hint}; available: {', '.join(have)}"
        )
    if precision != "auto" or len(cands) == 1:
        return cands[0], {"how": "requested" if precision != "auto" else "only one available"}
    rec = meta.get("runtime") or {}
    here = machine(threads)
    if rec.get("machine") == here:
        rows = [r for r in rec.get("candidates") or [] if Runtime.parse(r) in cands]
        if {Runtime.parse(r) for r in rows} == set(cands):
            return choose(rows), {"how": "recorded at export on this CPU", "candidates": rows}
    memo_key = json.dumps(
        [meta.get("files"), sorted(c.key for c in cands), here], sort_keys=True, default=str
    )
    with _MEASURED_LOCK:
        rows = _MEASURED.get(memo_key)
    if rows is not None:  # a reload of the same models: the same measurement
        return choose(rows), {
            "how": "measured at load (earlier in this process)",
            "candidates": rows,
            "machine": here,
        }
    log.info("measuring %d runtimes on this CPU (%s)", len(cands), here["cpu"]["cpu"])
    ev, im, kind = check_inputs(model_dir, meta)
    rows = measure(model_dir, meta, cands, ev, im, threads, inputs=kind)
    gate(rows, recorded_recall(meta))
    with _MEASURED_LOCK:
        _MEASURED[memo_key] = rows
    rt = choose(rows)
    log.info(
        "runtime %s; %s",
        rt.key,
        ", ".join(
            f"{r['backend']}/{r['precision']} {r['event_ms']:.1f} ms"
            f"{'' if r['admitted'] else ' (gated out)'}"
            for r in rows
        ),
    )
    return rt, {"how": "measured at load", "candidates": rows, "machine": here}
