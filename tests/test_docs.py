"""The README and the deployment files name the settings the code reads, and only those."""

import json
import re
import shutil
import subprocess

import pyarrow.parquet as pq
import pytest
import yaml

from app.settings import Settings

from .helpers import ADMIN, ROOT, Service

SETTINGS = {f"E4P_{name.upper()}" for name in Settings.model_fields}


def test_the_readme_documents_every_setting():
    table = [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("| `E4P_")]
    documented = {v for line in table for v in re.findall(r"`(E4P_\w+)`", line.split("|")[1])}
    assert documented == SETTINGS


def test_the_deployment_files_set_only_settings_the_code_reads():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    used = {v for service in compose["services"].values() for v in (service.get("environment") or {})
            if v.startswith("E4P_")}
    used |= set(re.findall(r"\bENV (E4P_\w+)", (ROOT / "Dockerfile").read_text()))
    assert used and used <= SETTINGS, used - SETTINGS
    # e4p as PID 1 would keep the zombies of what its job processes leave behind (torchrun's ranks)
    assert all(s.get("init") for name, s in compose["services"].items() if name != "postgres"), compose["services"]


def _readme_block(heading: str) -> str:
    """The first ```sh block after `heading` in the README."""
    text = (ROOT / "README.md").read_text()
    return text[text.index(heading):].split("```sh\n", 1)[1].split("```", 1)[0]


@pytest.mark.skipif(shutil.which("curl") is None or shutil.which("openssl") is None, reason="needs curl and openssl")
def test_the_readme_curl_tour_creates_a_project_and_uploads_its_datasets(tmp_path):
    # the tour as a new user pastes it, up to its job polling: curl --data-binary labels the body
    # form data, and the server once refused that with a 415, so the README's uploads all failed
    tour = _readme_block("## A tour with curl")
    tour = tour[:tour.index("# jobs:")]
    assert "--data-binary @$SRC.parquet" in tour
    svc = Service(tmp_path / "var").start_server()
    try:
        script = (tour.replace("http://127.0.0.1:8000", svc.url).replace("$(cat var/admin.key)", ADMIN)
                  .replace("-d '{", "-w '\\n%{http_code}\\n' -d '{")
                  .replace("--data-binary @$SRC.parquet", "--data-binary @$SRC.parquet -w '\\n%{http_code}\\n'"))
        (tmp_path / ".venv").symlink_to(ROOT / ".venv")
        r = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        lines = [line for line in r.stdout.splitlines() if line and not line.startswith("e4p: wrote")]
        bodies, codes = lines[0::2], lines[1::2]
        assert codes == ["201", "201", "201"], r.stdout
        project, pt, pm = (json.loads(b) for b in bodies)
        assert project["name"] == "atx" and project["action_horizon"] == 16
        for ds, source, episodes in ((pt, "pt", 30), (pm, "pm", 10)):
            frames = pq.read_metadata(tmp_path / f"{source}.parquet").num_rows
            assert (ds["source"], ds["n_episodes"], ds["n_frames"]) == (source, episodes, frames)
    finally:
        svc.close()


def test_every_call_in_the_api_docs_says_what_it_does(api):
    # /docs is where a lab reads the contract: GET /jobs/{id} (what a station polls), the tus calls and
    # ten more had a bare path there
    ops = api.get("http://testserver/openapi.json").json()["paths"]
    bare = [f"{method.upper()} {path}" for path, by_method in ops.items() for method, op in by_method.items()
            if not (op.get("description") or "").strip()]
    assert not bare, bare
