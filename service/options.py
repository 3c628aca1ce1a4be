"""The options of a ``POST /localize`` request and their defaults.

Options come from the query string (:func:`query_options`, for binary bodies) and the JSON
body; :func:`resolve_options` validates them against the limits and fills in ``rerank`` and
``fix_threshold``. The re-ranking defaults are EVPR_* settings, else what ``model.json`` chose
on val, else a fallback; ``GET /info`` reports the same values.
"""

from __future__ import annotations

from fastapi import Request
from pydantic import ValidationError
from starlette.exceptions import HTTPException

from service.resources import Resources
from service.schemas import LocalizeOptions
from service.settings import Settings

_OPTION_FIELDS = set(LocalizeOptions.model_fields)

#: Re-ranking depth when neither the request, the settings nor model.json give one.
FALLBACK_RERANK_DEPTH = 20


def _invalid_option(exc: ValidationError) -> HTTPException:
    """The 422 of the first error of validating :class:`LocalizeOptions`."""
    first = exc.errors()[0]
    return HTTPException(422, f"invalid option {first['loc'][0]!r}: {first['msg']}")


def query_options(request: Request) -> tuple[dict, int | None, int | None]:
    """Options and sensor geometry from the query string (422 on unknown or bad ones)."""
    q = request.query_params
    unknown = set(q) - _OPTION_FIELDS - {"width", "height"}
    if unknown:
        raise HTTPException(
            422,
            f"unknown query parameter(s): {', '.join(sorted(unknown))} (known: "
            f"{', '.join(sorted(_OPTION_FIELDS | {'width', 'height'}))})",
        )
    opts: dict = {k: v for k, v in q.items() if k in _OPTION_FIELDS}
    if "windows_ms" in opts:  # a comma-separated list in the query string
        opts["windows_ms"] = [v.strip() for v in opts["windows_ms"].split(",")]
    try:
        LocalizeOptions.model_validate(opts)
    except ValidationError as exc:
        raise _invalid_option(exc) from None
    dims = []
    for key in ("width", "height"):
        v = q.get(key)
        if v is not None and not (v.isdigit() and 0 < int(v) <= 65535):
            raise HTTPException(
                422, f"query parameter {key} must be an integer in 1..65535, got {v!r}"
            )
        dims.append(int(v) if v is not None else None)
    return opts, dims[0], dims[1]


def default_rerank_depth(s: Settings, res: Resources | None) -> int:
    """EVPR_DEFAULT_RERANK_DEPTH if set, else model.json's depth (chosen on val), else 20."""
    if s.default_rerank_depth is not None:
        return s.default_rerank_depth
    model_depth = res.models.rerank_depth if res is not None else None
    return model_depth or FALLBACK_RERANK_DEPTH


def rerank_distance_weight(s: Settings, res: Resources | None) -> float:
    """EVPR_RERANK_DISTANCE_WEIGHT if set, else model.json's (chosen on val), else 0."""
    if s.rerank_distance_weight is not None:
        return float(s.rerank_distance_weight)
    return res.models.rerank_distance_weight if res is not None else 0.0


def rerank_edge_weight(s: Settings, res: Resources | None) -> float:
    """EVPR_RERANK_EDGE_WEIGHT if set, else model.json's (chosen on val), else 0; 0 also when
    the index's edge maps do not fit the models (``Resources.edges``)."""
    if res is None or not res.edges:
        return 0.0
    if s.rerank_edge_weight is not None:
        return float(s.rerank_edge_weight)
    return res.models.rerank_edge_weight


def default_rerank(s: Settings, res: Resources | None) -> bool:
    """EVPR_DEFAULT_RERANK if set, else model.json's recommendation (re-ranking beat the
    retrieval order on val in training), else True (the paper's method)."""
    return default_rerank_source(s, res)[0]


def default_rerank_source(s: Settings, res: Resources | None) -> tuple[bool, str]:
    """:func:`default_rerank` and where it comes from: ``"EVPR_DEFAULT_RERANK"``,
    ``"model.json"`` or ``"fallback"`` (model.json does not say: older models)."""
    if s.default_rerank is not None:
        return s.default_rerank, "EVPR_DEFAULT_RERANK"
    rec = res.models.rerank_recommended if res is not None else None
    return (True, "fallback") if rec is None else (rec, "model.json")


def resolve_options(
    raw: dict, s: Settings, res: Resources | None = None
) -> tuple[LocalizeOptions, int, int]:
    """Validated options (``rerank`` resolved) and the effective ``(top_k, rerank_depth)``."""
    try:
        opts = LocalizeOptions.model_validate(raw)
    except ValidationError as exc:
        raise _invalid_option(exc) from None
    for name in ("top_k", "rerank_depth"):
        v = getattr(opts, name)
        if v is not None and v > s.max_top_k:
            raise HTTPException(
                422, f"invalid option {name!r}: {v} exceeds the limit of {s.max_top_k}"
            )
    if opts.session is None and (opts.sequence is not None or opts.sequence_method):
        raise HTTPException(422, "sequence and sequence_method need a session")
    if opts.sequence is not None and opts.sequence > s.session_history:
        raise HTTPException(
            422,
            f"invalid option 'sequence': {opts.sequence} exceeds the session history of "
            f"{s.session_history} (EVPR_SESSION_HISTORY)",
        )
    if opts.rerank is None:
        opts = opts.model_copy(update={"rerank": default_rerank(s, res)})
    if opts.fix_threshold is None and s.fix_threshold is not None:
        opts = opts.model_copy(update={"fix_threshold": s.fix_threshold})
    return opts, opts.top_k or s.default_top_k, opts.rerank_depth or default_rerank_depth(s, res)
