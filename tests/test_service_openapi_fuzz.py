"""A bounded property-based fuzz of the HTTP API from its own OpenAPI document
(schemathesis), against a real server on 127.0.0.1: no server error, and every
reply conforms to the schema (status code, content type, body). The admin endpoints
are left out. What the schema cannot express (image shapes, base64 lengths) is
refused with the documented 4xx, which the schema declares."""

import hypothesis
import pytest
import schemathesis
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.testing import RunningServer
from training.synthetic_bundle import write_test_bundle

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

TOKEN = "fuzz-token"


def test_the_api_keeps_to_its_schema(tmp_path):
    tb = write_test_bundle(tmp_path / "bundle")
    checks = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
    tried = []
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False, max_age_s=0) as srv:
        schema = schemathesis.openapi.from_url(srv.url + "/openapi.json")
        for result in schema.get_all_operations():
            op = result.ok()
            if op.path.startswith("/v1/admin"):
                continue
            tried.append(f"{op.method.upper()} {op.path}")

            @hypothesis.given(case=op.as_strategy())
            @hypothesis.settings(max_examples=40, deadline=None, derandomize=True, database=None,
                                 suppress_health_check=list(hypothesis.HealthCheck))
            def fuzz(case):
                case.call_and_validate(base_url=srv.url, headers={"Authorization": f"Bearer {TOKEN}"}, checks=checks)

            fuzz()
        outcomes: dict[str, float] = {}  # act requests by outcome
        for family in srv.server.metrics.registry.collect():
            for sample in family.samples:
                if sample.name == "focuspool_requests_total":
                    outcomes[sample.labels["outcome"]] = outcomes.get(sample.labels["outcome"], 0) + sample.value
    assert "POST /v1/act" in tried and "GET /v1/model" in tried and len(tried) >= 6
    # the fuzzer really reached the act endpoint, and was refused with 4xx codes, not 500s
    assert sum(outcomes.values()) >= 20 and "internal" not in outcomes, outcomes
