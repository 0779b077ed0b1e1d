"""compose.yaml against the Compose Specification's JSON schema (there is no Docker engine here)."""

from __future__ import annotations

import json

import jsonschema
import pytest
import yaml

from conftest import REPO

SCHEMA = REPO.parent / "shared" / "schemas" / "compose-spec.json"


def compose():
    return yaml.safe_load((REPO / "compose.yaml").read_text())


@pytest.mark.skipif(not SCHEMA.is_file(), reason=f"{SCHEMA} is not present")
def test_compose_file_follows_the_compose_spec():
    jsonschema.validate(compose(), json.loads(SCHEMA.read_text()))


def test_router_image_is_pinned():
    image = compose()["services"]["zenoh"]["image"]
    name, _, tag = image.partition(":")
    assert name == "eclipse/zenoh" and tag and tag != "latest"
