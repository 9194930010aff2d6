"""Schemathesis over the OpenAPI schema: no generated request may get a 5xx."""

import tempfile
from pathlib import Path

import hypothesis
import schemathesis

from app.auth import bootstrap_admin
from app.db import get_database, upgrade
from app.main import create_app
from app.settings import Settings

from ..helpers import ADMIN


def _app():
    # module level: schemathesis builds its parametrisation at import time
    settings = Settings(data_dir=Path(tempfile.mkdtemp(prefix="e4p-fuzz-")) / "var", admin_key=ADMIN,
                        max_upload_bytes=2**20)
    upgrade(settings)
    with get_database(settings.db_url).write() as s:
        bootstrap_admin(s, settings)
    return create_app(settings)


# tus PATCH bodies are raw bytes, like the one-shot upload's
schemathesis.serializer.alias("application/offset+octet-stream", "application/octet-stream")
schema = schemathesis.openapi.from_asgi("/openapi.json", _app())


@schema.parametrize()
@hypothesis.settings(max_examples=30, deadline=None, suppress_health_check=list(hypothesis.HealthCheck),
                     derandomize=True)
def test_no_server_errors(case):
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {ADMIN}"}
    response = case.call()
    assert response.status_code < 500, (case.method, case.path, response.status_code, response.text[:500])
