"""Initial weights for training: a trained network's branches, or the shipped pretrained ones.

The paper starts both branches from ImageNet VGG16 (Sec. III-B, IV-A); ``--vgg-weights`` does
that for ``paper``. ``lite`` has no public weights, and the demo route has only 174 train
places, so ``--init`` starts the two branches (backbones, retrieval heads, NetVLAD centres)
from another run instead: any evpr checkpoint of the same architecture, or ``pretrained``,
the weights this repository ships in ``evpr/pretrained/`` (trained on simulated routes of
other seeds than the ones we evaluate on; ``scripts/pretrain_lite.sh`` rebuilds them).

An init file (``evpr-init/1``) is a slim checkpoint: the model config and the branches'
tensors (backbone, retrieval head, the joint classification head) in float16 (half the size;
the k-means init they replace is far coarser), plus where they came from. It may also carry a
trained **re-ranker**: the classification heads of both branches and the MLP (and its fixed
Count Sketch) of a re-ranker stage run on those branches, with the head config they were built
to (``reranker = {"heads": {field: value}, "state_dict": {...}}``). The retrieval stage never
loads it (its joint heads are the branches' own); the re-ranker stage starts from it when its
heads have that config (:func:`load_reranker_init`), instead of fresh heads: on two routes that
turned a test gain over retrieval of +0.002 / +0.006 into +0.015 / +0.010 (two stage seeds
each; docs/training.md).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from evpr.core.atomic import atomic_path
from evpr.core.errors import ModelError
from evpr.core.hashing import sha256_file
from evpr.learning.model.checkpoint import FORMAT as CKPT_FORMAT
from evpr.learning.model.config import RERANKER_FIELDS
from evpr.learning.model.network import CrossModalNet

log = logging.getLogger(__name__)

FORMAT = "evpr-init/1"
#: ``--init pretrained`` resolves to ``PRETRAINED_DIR / f"{preset}-synthetic.pt"``.
PRETRAINED_DIR = Path(__file__).resolve().parents[2] / "pretrained"
#: State-dict prefixes an init carries: the two branches (one when they are shared).
BRANCHES = ("event_branch.", "image_branch.")


def is_reranker_key(key: str) -> bool:
    """A state-dict key of the re-ranker's trainable part: a classification head or the
    re-ranker (CBP + MLP)."""
    return ".classification." in key or key.startswith("reranker.")


def reranker_heads(config: dict[str, Any]) -> dict[str, Any]:
    """The :data:`RERANKER_FIELDS` of a model config dict (what a carried re-ranker fits)."""
    return {k: config.get(k) for k in sorted(RERANKER_FIELDS)}


def pretrained_path(preset: str) -> Path:
    """The shipped init file of ``preset``; ModelError when there is none."""
    path = PRETRAINED_DIR / f"{preset}-synthetic.pt"
    if not path.is_file():
        have = sorted(p.name for p in PRETRAINED_DIR.glob("*-synthetic.pt"))
        raise ModelError(
            f"no pretrained weights for preset {preset!r} (shipped: {', '.join(have) or 'none'}; "
            "scripts/pretrain_lite.sh builds lite's)"
        )
    return path


def resolve_init(init: str | Path, preset: str) -> Path:
    """``"pretrained"`` -> the shipped file of ``preset``; anything else is a path."""
    if str(init) == "pretrained":
        return pretrained_path(preset)
    path = Path(init)
    if not path.is_file():
        raise ModelError(
            f"--init {path}: no such file (a checkpoint, an init file or 'pretrained')"
        )
    return path


def init_source_of(init: str | Path, preset: str = "lite") -> dict[str, Any]:
    """The provenance of the init file ``init`` (``"pretrained"``: the shipped one of
    ``preset``) with its sha256: what a file continued from it records as its ``init``.
    ModelError when it has none (a training checkpoint: its routes are unknown)."""
    path = resolve_init(init, preset)
    source = _read(path).get("source")
    if not isinstance(source, dict) or "route_seeds" not in source:
        raise ModelError(
            f"{path}: no provenance (route seeds) to carry: continue from an init file "
            "(scripts/pretrain_lite.sh writes them)"
        )
    return {**source, "sha256": sha256_file(path)}


def _mismatches(own: dict[str, torch.Tensor], src: dict[str, torch.Tensor]) -> tuple[list, list]:
    """Keys of ``own`` absent from ``src``, and ``"key (src shape) != (own shape)"`` of those
    present with another shape."""
    missing = [k for k in own if k not in src]
    wrong = [
        f"{k} {tuple(src[k].shape)} != {tuple(v.shape)}"
        for k, v in own.items()
        if k in src and tuple(src[k].shape) != tuple(v.shape)
    ]
    return missing, wrong


def _copy_into(
    model: CrossModalNet,
    state: dict[str, torch.Tensor],
    own: dict[str, torch.Tensor],
    src: dict[str, torch.Tensor],
) -> None:
    """Load ``src``'s tensors of the keys of ``own`` into ``model`` (its ``state`` updated),
    each cast to the model's dtype."""
    state.update({k: src[k].to(dtype=v.dtype) for k, v in own.items()})
    model.load_state_dict(state)


def _read(path: Path) -> dict[str, Any]:
    try:  # an init file holds tensors, strings and numbers only: no code is unpickled
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - a full checkpoint may hold other objects
        try:
            d = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001 - truncated / not a torch file
            raise ModelError(f"cannot read init weights {path}: {exc}") from exc
    if not isinstance(d, dict) or d.get("format") not in (FORMAT, CKPT_FORMAT):
        fmt = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise ModelError(
            f"{path}: not an evpr checkpoint or init file (format {fmt!r}, expected "
            f"{CKPT_FORMAT!r} or {FORMAT!r})"
        )
    if not isinstance(d.get("state_dict"), dict) or not isinstance(d.get("config"), dict):
        raise ModelError(f"{path}: no 'state_dict' or 'config'")
    return d


def load_init(model: CrossModalNet, path: str | Path) -> dict[str, Any]:
    """Copy the branch weights of ``path`` into ``model`` (in place, cast to its dtype).

    Every branch tensor of ``model`` must be in the file with the same shape: a different
    architecture (another preset, other input sizes, shared against separate branches) is a
    ModelError naming the first mismatches, never a partial load. The one exception: when the
    file's classification heads were built to another head config (a re-ranker stage's
    checkpoint, ``lite``: on the local features), the model's stay as they are. Returns what
    was loaded: ``{"path", "sha256", "tensors", "classification_heads", "source"}``
    (``source``: the file's own provenance).
    """
    path = Path(path)
    d = _read(path)
    src: dict[str, torch.Tensor] = d["state_dict"]
    state = model.state_dict()
    # a re-ranker stage's checkpoint has its classification heads built to the stage's config
    # (lite: on the local features), not to the joint training's: those stay fresh here
    other_heads = reranker_heads(d["config"]) != reranker_heads(model.config.to_dict())
    own = {
        k: v
        for k, v in state.items()
        if k.startswith(BRANCHES) and not (other_heads and is_reranker_key(k))
    }
    missing, wrong = _mismatches(own, src)
    if missing or wrong:
        bad = (missing + wrong)[:4]
        raise ModelError(
            f"{path}: its weights do not fit this network ({d['config'].get('name')!r} "
            f"against {model.config.name!r}; {len(missing)} missing, {len(wrong)} of another "
            f"shape: {'; '.join(bad)})"
        )
    _copy_into(model, state, own, src)
    info = {
        "path": str(path),
        "sha256": sha256_file(path),
        "tensors": len(own),
        "classification_heads": not other_heads,
        "source": d.get("source", {"checkpoint": str(path)}),
    }
    log.info(
        "initial weights: %d tensors of both branches from %s%s", len(own), path,
        " (its classification heads have another config: those start fresh)" if other_heads else "",
    )  # fmt: skip
    return info


def load_reranker_init(model: CrossModalNet, path: str | Path) -> dict[str, Any] | None:
    """Copy the re-ranker carried by ``path`` (classification heads + MLP) into ``model``: an
    init file's ``reranker``, or a whole checkpoint's own heads and MLP.

    Returns None, and changes nothing, when the file carries none or one built to other heads
    than ``model``'s (:func:`reranker_heads`; a log line names the difference); a re-ranker
    of the same heads but other tensor shapes is a ModelError. Otherwise
    ``{"path", "sha256", "tensors", "heads"}``.
    """
    path = Path(path)
    d = _read(path)
    rr = d.get("reranker")
    if rr is None and d.get("format") == CKPT_FORMAT:  # a whole network: its own re-ranker
        sd = {k: v for k, v in d["state_dict"].items() if is_reranker_key(k)}
        rr = {"heads": reranker_heads(d["config"]), "state_dict": sd}
    if not isinstance(rr, dict) or not isinstance(rr.get("state_dict"), dict):
        return None
    own_heads = reranker_heads(model.config.to_dict())
    if rr.get("heads") != own_heads:
        diff = {k: v for k, v in (rr.get("heads") or {}).items() if own_heads.get(k) != v}
        log.info("%s: its re-ranker has other heads (%s); the re-ranker starts afresh", path, diff)
        return None
    src: dict[str, torch.Tensor] = rr["state_dict"]
    state = model.state_dict()
    own = {k: v for k, v in state.items() if is_reranker_key(k)}
    missing, wrong = _mismatches(own, src)
    if missing or wrong:
        raise ModelError(
            f"{path}: its re-ranker does not fit this network ({(missing + wrong)[:4]})"
        )
    _copy_into(model, state, own, src)
    log.info("initial re-ranker: %d tensors from %s", len(own), path)
    return {"path": str(path), "sha256": sha256_file(path), "tensors": len(own), "heads": own_heads}


def _half(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in sd.items()}


def write_init(
    checkpoint: str | Path,
    out: str | Path,
    source: dict[str, Any],
    reranker: str | Path | None = None,
) -> Path:
    """Write the slim init file of ``checkpoint`` to ``out`` (atomically): its config and
    branch tensors in float16 (integer buffers as they are), with ``source`` (where the
    weights came from: route seeds, steps, commit) recorded in it.

    ``reranker``: a re-ranker stage's checkpoint trained on ``checkpoint`` (the same frozen
    backbones and retrieval heads, else a ModelError); its heads and MLP are carried too.
    """
    d = _read(Path(checkpoint))
    branches = {k: v for k, v in d["state_dict"].items() if k.startswith(BRANCHES)}
    if not branches:
        raise ModelError(f"{checkpoint}: no branch weights")
    doc = {"format": FORMAT, "config": d["config"], "state_dict": _half(branches)}
    if reranker is not None:
        r = _read(Path(reranker))
        rsd = r["state_dict"]
        moved = [
            k
            for k, v in branches.items()
            if not is_reranker_key(k) and (k not in rsd or not torch.equal(rsd[k], v))
        ]
        if moved:
            raise ModelError(
                f"{reranker}: not a re-ranker trained on {checkpoint} (other retrieval "
                f"weights: {moved[:3]})"
            )
        heads = {k: v for k, v in rsd.items() if is_reranker_key(k)}
        doc["reranker"] = {"heads": reranker_heads(r["config"]), "state_dict": _half(heads)}
    doc["source"] = source
    out = Path(out)
    with atomic_path(out, parents=True) as tmp:
        torch.save(doc, tmp)
    return out
