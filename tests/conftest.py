from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from app.auth import bootstrap_admin
from app.db import get_database, upgrade
from app.main import create_app
from app.settings import Settings

from .helpers import ADMIN, Service, pg_database_or_skip


@pytest.fixture
def settings(tmp_path, request) -> Settings:
    """Test settings; a test changes some with `@pytest.mark.parametrize("settings", [{...}], indirect=True)`."""
    return Settings(**{"data_dir": tmp_path / "var", "admin_key": ADMIN, "max_upload_bytes": 50 * 2**20,
                       **getattr(request, "param", {})})


def _in_process(settings):
    upgrade(settings)
    with get_database(settings.db_url).write() as s:
        bootstrap_admin(s, settings)
    app = create_app(settings)
    with TestClient(app, base_url="http://testserver/api/v1", headers={"Authorization": f"Bearer {ADMIN}"}) as c:
        c.app_settings = settings
        yield c
    get_database.cache_clear()


@pytest.fixture
def api(settings):
    """The app in-process on a real SQLite file (for request/response behaviour)."""
    yield from _in_process(settings)


@pytest.fixture
def pg_api(settings):
    """`api` on a fresh database of the machine's PostgreSQL; skipped where there is none."""
    url, drop = pg_database_or_skip()
    try:
        yield from _in_process(settings.model_copy(update={"database_url": url}))
    finally:
        drop()


@pytest.fixture
def service(tmp_path):
    """Real server and worker processes; the test starts what it needs."""
    svc = Service(tmp_path / "var", E4P_LEASE_SECONDS=3, E4P_HEARTBEAT_SECONDS=0.5, E4P_POLL_SECONDS=0.1,
                  E4P_PLUGINS="tests.plugins.sleepy")
    yield svc
    svc.close()


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    # lets fixtures see whether the test failed (the dashboard tests screenshot on failure)
    outcome = yield
    rep = outcome.get_result()
    setattr(item, "rep_" + rep.when, rep)
