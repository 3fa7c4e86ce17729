"""The OpenAPI schema documents everything, and the server keeps to it (schemathesis, admin token)."""

from __future__ import annotations

from typing import Any

import hypothesis
import pytest
import schemathesis
from fastapi.testclient import TestClient
from schemathesis.checks import not_a_server_error
from schemathesis.generation import GenerationMode
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from bench.support.logbook_fill import RecordingDaemon
from tests.server_support import Env, add_crop_and_report, auth, make_app

pytest_plugins = ("tests.server_fixtures",)


@pytest.fixture
def schema_doc(client: TestClient) -> dict[str, Any]:
    return client.get("/openapi.json", headers=auth("office")).json()


def test_every_route_documents_its_response(schema_doc: dict[str, Any]) -> None:
    for path, ops in schema_doc["paths"].items():
        for method, op in ops.items():
            where = f"{method.upper()} {path}"
            assert op.get("summary"), where
            ok = op["responses"].get("200")
            assert ok and ok.get("content"), where
            for media, body in ok["content"].items():
                s = body["schema"]
                assert "$ref" in s or s.get("type") == "string", (where, media, s)  # a model, or text/bytes
                if media.endswith("json"):
                    assert "$ref" in s, f"{where}: JSON without a response_model"
            for status in ("401", "404", "422", "500"):
                if path != "/api/v1/health":
                    ref = op["responses"][status]["content"]["application/json"]["schema"]["$ref"]
                    assert ref.endswith("/ErrorResponse"), (where, status)
            for param in op.get("parameters", []):
                assert param.get("description"), (where, param["name"])


def test_every_model_field_is_described(schema_doc: dict[str, Any]) -> None:
    schemas = schema_doc["components"]["schemas"]
    assert {"Status", "Acquisition", "Capture", "Image", "StockCollection", "Job", "ErrorResponse"} <= set(
        schemas
    )
    for name, model in schemas.items():
        assert model.get("description"), f"model {name} has no docstring"
        for field, prop in model.get("properties", {}).items():
            assert prop.get("description"), f"{name}.{field} undocumented"


CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]
EXAMPLES = 5  # per operation and mode: the whole run stays well under a minute on 2 cores


def test_api_conforms_to_its_schema(env: Env, daemon: RecordingDaemon) -> None:
    """Generated requests, valid and invalid, to every operation of the live schema (admin token).

    schemathesis's pytest plugin does not run under this pytest, so each operation's strategy drives a
    Hypothesis test here; its lifespan (the app's logbook) stays up for the run and is shut at the end.
    """
    view_id = add_crop_and_report(env, env.filled.stock_ids[0])
    app = make_app(env)
    api = schemathesis.openapi.from_asgi("/openapi.json", app, headers=auth("admin"))
    operations = [result.ok() for result in api.get_all_operations()]  # type: ignore[union-attr]
    assert len(operations) >= 24
    f = env.filled
    known = {
        "acquisition_id": f.target_id,
        "capture_id": f.capture_ids[-1],
        "image_id": next(iter(f.files)),
        "stock_id": f.stock_ids[0],
        "job_id": f.job_ids[-1],
        "row": f.row,
        "view_id": view_id,
        "kind": "rgb",
    }
    try:
        for operation in operations:
            params = {p.name: known[p.name] for p in operation.path_parameters}
            query = {p.name: known[p.name] for p in operation.query if p.is_required}
            # generated everything, valid and invalid; then valid data against resources that exist
            runs: list[tuple[GenerationMode, dict[str, Any] | None, dict[str, Any] | None]] = [
                (GenerationMode.POSITIVE, None, None),
                (GenerationMode.NEGATIVE, None, None),
            ]
            runs += [(GenerationMode.POSITIVE, params or None, query or None)] if params or query else []
            for mode, fixed, fixed_query in runs:

                @hypothesis.given(
                    case=operation.as_strategy(generation_mode=mode, path_parameters=fixed, query=fixed_query)
                )
                @hypothesis.settings(
                    max_examples=EXAMPLES,
                    deadline=None,
                    derandomize=True,
                    database=None,
                    suppress_health_check=list(hypothesis.HealthCheck),
                )
                def exercise(case: Any) -> None:
                    case.call_and_validate(headers=auth("admin"), checks=CHECKS)

                try:
                    exercise()
                except hypothesis.errors.Unsatisfiable:
                    assert mode is GenerationMode.NEGATIVE, operation.label  # nothing to make invalid
                except (Exception, BaseExceptionGroup) as err:  # schemathesis reports a FailureGroup
                    raise AssertionError(f"{operation.label} ({mode.value}, path {fixed}): {err!r}") from err
    finally:
        asgi.shutdown_lifespans()  # schemathesis keeps the app's lifespan up; close the logbook now
    count, _, _ = app.state.metrics.snapshot()
    answered_ok = {(method, route) for (method, route, status), n in count.items() if status < 300}
    print("schemathesis:", sum(count.values()), "requests;", dict(sorted(count.items())))
    assert sum(count.values()) >= len(operations) * EXAMPLES
    # every operation also answered valid data with success
    assert {(op.method.upper(), op.path) for op in operations} <= answered_ok
