"""``evpr serve``: run the localisation service with uvicorn."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the localisation web service",
        description="Serve POST /localize over an index and exported models. Options default to "
        "the EVPR_* environment variables (see docs/service.md).",
    )
    p.add_argument("--index", type=Path, help="INDEX_DIR (env EVPR_INDEX_DIR)")
    p.add_argument("--models", type=Path, help="MODEL_DIR (env EVPR_MODELS_DIR)")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.add_argument("--workers", type=int, help="requests computed at once per process")
    p.add_argument(
        "--processes",
        type=int,
        help="serving processes sharing the port, the memory-mapped index, sessions and "
        "metrics (default 1, EVPR_PROCESSES)",
    )
    p.add_argument("--max-queue", type=int, help="requests admitted at once; more get 503")
    p.add_argument("--ort-threads", type=int, help="inference threads per graph")
    p.add_argument(
        "--backend",
        choices=("auto", "onnxruntime", "openvino"),
        help="inference backend (default auto, EVPR_BACKEND)",
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "int8"),
        help="inference precision (default auto, EVPR_PRECISION)",
    )
    p.add_argument("--faiss-threads", type=int, help="FAISS OpenMP threads")
    p.add_argument(
        "--dataset", type=Path, help="test samples for the web viewer (EVPR_DATASET_DIR)"
    )
    p.add_argument("--results", type=Path, help="results.json for the viewer (EVPR_RESULTS_FILE)")
    p.add_argument("--log-level", help="uvicorn log level (default info)")
    p.add_argument(
        "--log-format", choices=("json", "text"), help="log lines (default json, EVPR_LOG_FORMAT)"
    )
    p.set_defaults(func=_run)


def settings_from_args(args: argparse.Namespace):
    from service.settings import Settings

    overrides = {
        "index_dir": args.index,
        "models_dir": args.models,
        "host": args.host,
        "port": args.port,
        "workers": args.workers,
        "processes": getattr(args, "processes", None),
        "max_queue": args.max_queue,
        "ort_threads": args.ort_threads,
        "faiss_threads": args.faiss_threads,
        "backend": getattr(args, "backend", None),
        "precision": getattr(args, "precision", None),
        "dataset_dir": getattr(args, "dataset", None),
        "results_file": getattr(args, "results", None),
        "log_level": args.log_level,
        "log_format": getattr(args, "log_format", None),
    }
    from pydantic import ValidationError

    from evpr.core.errors import EvprError

    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        name = str(first["loc"][0]) if first["loc"] else "?"
        raise EvprError(
            f"invalid setting {name} (--{name.replace('_', '-')} or EVPR_{name.upper()}): "
            f"{first['msg']}"
        ) from None


def _run(args: argparse.Namespace) -> int:
    import logging.config

    import uvicorn

    from evpr.core.errors import EvprError
    from service.app import create_app
    from service.logs import log_config
    from service.resources import load_resources
    from service.settings import runtime_options

    settings = settings_from_args(args)
    config = log_config(settings.log_format, settings.log_level)
    logging.config.dictConfig(config)
    if not settings.index_dir or not settings.models_dir:
        raise EvprError("evpr serve needs --index INDEX_DIR and --models MODEL_DIR")
    # Load (and cross-check) before binding the port: a broken directory is a CLI error.
    res = load_resources(settings.models_dir, settings.index_dir, **runtime_options(settings))
    if settings.processes > 1:
        del res
        return _run_processes(settings, config)
    app = create_app(settings, resources=res)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=config,
        access_log=False,  # service.logs writes one access line per request, with its id
        timeout_graceful_shutdown=settings.shutdown_timeout_s,
    )
    return 0


def _run_processes(settings, config: dict) -> int:
    """``--processes N``: N serving processes (``service.worker.create``) under
    :mod:`service.supervisor`, with the shared directory, the prometheus multiprocess directory
    and per-process thread counts set in the environment they inherit (``service.multiproc``).
    """
    import os
    import shutil

    import uvicorn

    from service import supervisor
    from service.multiproc import make_shared_dir, settings_env

    made = settings.shared_dir is None
    shared = make_shared_dir() if made else settings.shared_dir
    metrics_dir = shared / "prometheus"
    if not made:  # a given directory: start its metrics afresh
        shutil.rmtree(metrics_dir, ignore_errors=True)
        metrics_dir.mkdir(parents=True)
    cores = os.cpu_count() or 1
    update = {"shared_dir": shared, "mmap_index": True}
    if settings.ort_threads is None:  # N processes x T threads: no more than the cores
        update["ort_threads"] = max(1, cores // settings.processes)
    if settings.faiss_threads is None:
        update["faiss_threads"] = 1
    if "workers" not in settings.model_fields_set:  # one request at a time per core's process
        update["workers"] = max(1, cores // settings.processes)
    os.environ.update(settings_env(settings.model_copy(update=update)))
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(metrics_dir)
    options = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "log_config": config,
        "access_log": False,
        "timeout_graceful_shutdown": settings.shutdown_timeout_s,
    }
    try:
        if supervisor.reuse_port_supported():  # one socket a process: the kernel balances
            return supervisor.run(settings.processes, options)
        uvicorn.run("service.worker:create", factory=True, workers=settings.processes, **options)
        return 0
    finally:
        if made:
            shutil.rmtree(shared, ignore_errors=True)
