"""The README and the deployment files name the settings the code reads, and only those."""

import re

import yaml

from app.settings import Settings

from .helpers import ROOT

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
