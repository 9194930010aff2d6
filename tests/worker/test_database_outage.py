"""A worker through a PostgreSQL restart: the job it was running is finished once, by it."""

import time

import pytest

from ..helpers import PG_ADMIN_URL, Service, pg_database_or_skip, wait_job


def test_a_job_that_ends_while_the_database_is_away_is_finished_by_its_first_attempt(tmp_path):
    psycopg = pytest.importorskip("psycopg")
    url, drop = pg_database_or_skip()
    name = url.rsplit("/", 1)[1]
    svc = Service(tmp_path / "var", E4P_DATABASE_URL=url, E4P_PLUGINS="tests.plugins.sleepy", E4P_LEASE_SECONDS=3,
                  E4P_HEARTBEAT_SECONDS=0.5, E4P_POLL_SECONDS=0.1)
    admin = psycopg.connect(PG_ADMIN_URL, autocommit=True)
    try:
        svc.start_server(workers=0)
        worker = svc.start_worker()
        with svc.client() as c:
            assert c.post("/projects", json={"name": "p"}).status_code == 201
            job = c.post("/projects/p/jobs", json={"kind": "sleep", "params": {"seconds": 4}}).json()["id"]
            wait_job(c, job, timeout=30, until=("running",))
            time.sleep(1)
            # the database refuses every connection (a restart, a failover) past the job's end
            admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
            admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
            time.sleep(6)
            admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
            done = wait_job(c, job, timeout=60)
            # before, the job process died writing the outcome: restarted, and the job ran again (attempt 2)
            assert (done["status"], done["attempts"], done["result"]["attempt"]) == ("succeeded", 1, 1), done
            assert worker.events("settle_retry") and not worker.events("worker_exit")
            again = c.post("/projects/p/jobs", json={"kind": "sleep", "params": {"seconds": 0.2}}).json()["id"]
            assert wait_job(c, again, timeout=60)["status"] == "succeeded"  # and it goes on taking jobs
        assert "Traceback" not in worker.output()
    finally:
        svc.close()
        admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
        admin.close()
        drop()
