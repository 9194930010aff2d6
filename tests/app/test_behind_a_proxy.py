"""e4p served under a path by a reverse proxy (E4P_ROOT_PATH): a real nginx stripping the path
off, and the path passed on to the server as it came."""

import re
from urllib.parse import urljoin

import httpx
import pytest

from e4p.client import Client, E4PError
from e4p.data import write_parquet

from ..helpers import ADMIN, NGINX, Nginx, Service, gaussian_frames


@pytest.fixture
def under_e4p(tmp_path):
    svc = Service(tmp_path / "var", E4P_ROOT_PATH="/e4p/", E4P_POLL_SECONDS=0.1)  # its slash is dropped
    svc.start_server(workers=1)
    yield svc
    svc.close()


def _use_it_as_a_station_does(url: str, tmp_path, project: str) -> None:
    with Client(url, ADMIN, state_dir=tmp_path / f"state-{project}", backoff=0.2) as c:
        c.create_project(project, action_horizon=2, auto_diagnose=False)
        path = write_parquet(gaussian_frames(40, 30, 2, 1.0, 3), tmp_path / f"{project}.parquet")
        ds = c.upload(path, project, "pt", chunk_size=64 * 1024)  # tus: several chunks to its Location
        assert ds["n_episodes"] == 40
        one_shot = write_parquet(gaussian_frames(20, 30, 2, 1.0, 4), tmp_path / f"{project}-2.parquet")
        assert c.upload(one_shot, project, "pm", resumable=False)["n_episodes"] == 20
        job = c.wait(c.submit(project, "describe", {"dataset_id": ds["id"]}), timeout=120)
        assert job["status"] == "succeeded", job


def _the_dashboard_and_docs_load(url: str) -> None:
    """Every link of the dashboard resolves under the path, as a browser resolves it."""
    page = httpx.get(url + "/")
    assert page.status_code == 200
    links = re.findall(r'(?:href|src)="([^"#:]+)"', page.text)
    assert {"static/app.js", "static/style.css", "docs"} <= set(links)
    for link in links:
        assert httpx.get(urljoin(url + "/", link)).status_code == 200, link
    assert httpx.get(url, follow_redirects=True).url == httpx.URL(url + "/")  # the bare path: to the page
    docs = httpx.get(url + "/docs").text  # Swagger UI: its script and the schema, under the path
    assert "'/e4p/openapi.json'" in docs and httpx.get(urljoin(url, re.search(r'src="(/e4p/[^"]+\.js)"', docs)[1])).is_success
    assert httpx.get(url + "/openapi.json").json()["servers"] == [{"url": "/e4p"}]  # "Try it out" goes there


def test_a_proxy_that_passes_the_path_on(under_e4p, tmp_path):
    # what nginx's `proxy_pass http://e4p:8000;` (no path) sends, as the server sees it directly
    _use_it_as_a_station_does(under_e4p.url + "/e4p", tmp_path, "passed")
    _the_dashboard_and_docs_load(under_e4p.url + "/e4p")
    # and the server's own address still serves it, for its host's probes and scripts
    assert httpx.get(under_e4p.url + "/healthz").json()["status"] == "ok"
    assert httpx.get(under_e4p.url + "/api/v1/projects", headers={"Authorization": f"Bearer {ADMIN}"}).status_code == 200


@pytest.mark.skipif(NGINX is None, reason="nginx is not installed (.ci/run installs it)")
def test_a_real_nginx_that_strips_the_path_off(under_e4p, tmp_path):
    # the tus Location was /api/v1/uploads/ID: resolved against the proxy's address it left the
    # path, and the client sent its chunks and key to whatever the host serves at /api/v1
    proxy = Nginx(tmp_path / "nginx", under_e4p.port)
    try:
        _use_it_as_a_station_does(proxy.url, tmp_path, "stripped")
        _the_dashboard_and_docs_load(proxy.url)
    finally:
        proxy.stop()


@pytest.mark.skipif(NGINX is None, reason="nginx is not installed (.ci/run installs it)")
def test_a_server_not_told_of_its_path_is_named_by_the_client(tmp_path):
    svc = Service(tmp_path / "var").start_server()
    proxy = Nginx(tmp_path / "nginx", svc.port)
    try:
        with Client(proxy.url, ADMIN, state_dir=tmp_path / "state") as c:
            c.create_project("p", action_horizon=2, auto_diagnose=False)  # plain calls go through
            path = write_parquet(gaussian_frames(4, 30, 2, 1.0, 3), tmp_path / "a.parquet")
            with pytest.raises(E4PError, match=r"served under /e4p and was not told so \(set E4P_ROOT_PATH=/e4p"):
                c.upload(path, "p", "pt")
        assert list((svc.data_dir / "uploads").glob("*.part")) == []  # the upload it made: removed
        # the proxy's address without its path: the proxy's own page, by its title (it was the whole HTML)
        with Client(proxy.url.removesuffix("/e4p"), ADMIN, state_dir=tmp_path / "state") as c:
            with pytest.raises(E4PError) as e:
                c.projects()
        assert e.value.status == 404 and re.search(r": 404 Not Found \(a page from nginx/[\d.]+ in front of e4p\)$", str(e.value)), str(e.value)
    finally:
        proxy.stop()
        svc.close()


def test_a_root_path_that_is_not_a_path_stops_the_server(tmp_path):
    svc = Service(tmp_path / "var", E4P_ROOT_PATH="https://lab.example/e4p")
    try:
        with pytest.raises(RuntimeError, match="E4P_ROOT_PATH.*is not a path: give the path the proxy serves"):
            svc.start_server()
    finally:
        svc.close()
