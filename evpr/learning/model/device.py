"""Device selection: CUDA when present, CPU otherwise; nothing in evpr assumes a CPU."""

from __future__ import annotations

import logging

import torch

from evpr.core.errors import EvprError

log = logging.getLogger(__name__)


def select_device(name: str = "auto") -> torch.device:
    """``"auto"`` -> CUDA if available else CPU; ``"cpu"``; ``"cuda"`` / ``"cuda:N"``.

    Raises:
        EvprError: CUDA was asked for but is not available, or the name is unknown.
    """
    name = (name or "auto").strip().lower()
    if name == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    elif name == "cpu":
        dev = torch.device("cpu")
    elif name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise EvprError(f"device {name!r} requested but CUDA is not available")
        try:
            dev = torch.device(name)
        except RuntimeError as exc:
            raise EvprError(f"bad device {name!r}: {exc}") from exc
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise EvprError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s)")
    else:
        raise EvprError(f"unknown device {name!r}; expected auto, cpu or cuda[:N]")
    log.debug("device: %s", dev)
    return dev


#: ``amp`` settings: ``"auto"`` (bf16 autocast where it was measured to pay: a CPU with native
#: bf16), ``True`` (also on CUDA), ``False`` (never)
AMP_CHOICES = (True, False, "auto")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512_BF16 or AMX tiles), as torch reports.

    Without them oneDNN emulates bf16 and autocast is several times slower than float32 (0.14x
    on an AVX2-only EPYC; 1.69x faster on an AVX512_BF16 EPYC, ``benchmarks/bench_train.py``).
    """
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    for name in checks:
        fn = getattr(torch.cpu, name, None)
        try:
            if fn is not None and fn():
                return True
        except Exception:  # noqa: BLE001 - a private torch probe: absent or failing means no
            continue
    return False


def check_amp(requested: object) -> None:
    """EvprError unless ``requested`` is one of :data:`AMP_CHOICES` (``1`` is not ``True``)."""
    if requested not in AMP_CHOICES or not isinstance(requested, (bool, str)):
        raise EvprError(f"amp={requested!r}: expected true, false or 'auto'")


def amp_enabled(device: torch.device, requested: bool | str) -> bool:
    """Whether training autocasts to bfloat16 on ``device``.

    ``requested``: ``False`` never; ``True`` on CUDA, and on a CPU with native bf16
    (:func:`cpu_has_native_bf16`; elsewhere it is emulated, slower, and ignored); ``"auto"`` only
    on a CPU with native bf16 (measured there: 1.69x the float32 steps per second for ``lite``,
    docs/training.md), never on CUDA unless asked for with ``True``.

    Raises:
        EvprError: ``requested`` is none of :data:`AMP_CHOICES`.
    """
    check_amp(requested)
    if requested is False:
        return False
    if device.type == "cuda":
        return requested is True
    if device.type == "cpu" and cpu_has_native_bf16():
        return True
    if requested is True:
        log.info("amp: this CPU has no native bf16 (AVX512_BF16, AMX); training in float32")
    return False
