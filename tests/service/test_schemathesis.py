"""schemathesis over the service's own OpenAPI document (#15): generated requests, schema-valid
and schema-invalid, to every operation; no 5xx, and every answer conforms to the document
(status codes, content types, response schemas).

The check ``positive_data_acceptance`` (a schema-valid request must not be refused) is left out:
the schema cannot say that events lie inside the sensor or are sorted in time, and such
requests are refused with a 422 by design. Examples per operation and mode:
``EVPR_SCHEMATHESIS_EXAMPLES`` (default 100).
"""

from __future__ import annotations

import os
import time

import pytest

schemathesis = pytest.importorskip("schemathesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis.generation.modes import GenerationMode  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

EXAMPLES = int(os.environ.get("EVPR_SCHEMATHESIS_EXAMPLES", "100"))


@pytest.fixture
def schema(make_app):
    return schemathesis.openapi.from_asgi("/openapi.json", make_app(default_rerank=None))


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_no_server_errors_and_answers_conform(schema, mode, capsys):
    ops = [r.ok() for r in schema.get_all_operations()]
    assert {op.label for op in ops} >= {
        "POST /localize",
        "GET /sessions/{session_id}",
        "POST /admin/reload",
    }
    cases, t0, failures = 0, time.perf_counter(), []
    for op in ops:

        @given(case=op.as_strategy(generation_mode=mode))
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def run(case):
            nonlocal cases
            cases += 1
            case.call_and_validate(excluded_checks=[positive_data_acceptance])

        try:
            run()
        except Unsatisfiable:  # no parameter or body to make invalid (GET /healthz, ...)
            assert mode == GenerationMode.NEGATIVE, op.label
        except BaseException as exc:  # schemathesis raises an ExceptionGroup of failures
            failures.append(f"{op.label}: {exc}")
    with capsys.disabled():
        print(f"\nschemathesis {mode}: {cases} cases, {time.perf_counter() - t0:.1f} s")
    assert not failures, "\n\n".join(failures)
