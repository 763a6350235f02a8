"""Authentication: open on localhost while no key exists, a key on every request once one does."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from svc_helpers import LOCAL_CLIENT

from service.api.app import create_app
from service.api.deps import get_owner
from service.context import Services
from service.settings import Settings


@pytest.fixture
def remote(services: Services):
    with TestClient(create_app(services=services, maintenance=False), client=("203.0.113.7", 4000)) as client:
        yield client


def test_no_key_means_local_clients_only(client: TestClient, remote: TestClient) -> None:
    assert client.post("/jobs", json={}).status_code == 201
    refused = remote.post("/jobs", json={})
    assert refused.status_code == 401 and "only serves clients on its own machine" in refused.json()["detail"]
    assert remote.get("/options").status_code == 401 and client.get("/options").status_code == 200
    assert refused.headers["www-authenticate"].startswith("ApiKey")
    assert remote.get("/healthz").status_code == 200 and remote.get("/readyz").status_code == 200


def test_once_a_key_exists_every_request_needs_one(services: Services, client: TestClient, remote) -> None:
    local_job = client.post("/jobs", json={}).json()["id"]
    row, secret = services.keys.create("ci")
    for c in (client, remote):
        missing = c.get("/jobs")
        assert missing.status_code == 401 and "requires an API key" in missing.json()["detail"]
        assert c.get("/jobs", headers={"X-API-Key": "nr2_nope_nope"}).status_code == 401
        assert c.get("/jobs", headers={"X-API-Key": secret}).status_code == 200
        assert c.get("/jobs", headers={"Authorization": f"Bearer {secret}"}).status_code == 200
    # Jobs made before the key belong to no key.
    assert client.get(f"/jobs/{local_job}", headers={"X-API-Key": secret}).status_code == 404
    created = remote.post("/jobs", json={}, headers={"X-API-Key": secret}).json()["id"]
    page = remote.get("/jobs", headers={"X-API-Key": secret}).json()
    assert [j["id"] for j in page["items"]] == [created]
    services.keys.revoke(row.id)
    revoked = remote.get("/jobs", headers={"X-API-Key": secret})
    assert revoked.status_code == 401 and "revoked" in revoked.json()["detail"]
    # Health checks stay open for probes; everything else needs a key.
    assert remote.get("/healthz").status_code == 200 and remote.get("/readyz").status_code == 200
    assert remote.get("/metrics").status_code == 401
    assert client.get("/options").status_code == 401
    _, other = services.keys.create("other")
    assert remote.get("/options", headers={"X-API-Key": other}).json()["limits"]["max_views"] == 8


def test_public_metrics_setting(services: Services, settings: Settings) -> None:
    services.keys.create("ci")
    services.settings = settings.model_copy(update={"public_metrics": True})
    with TestClient(create_app(services=services, maintenance=False), client=LOCAL_CLIENT) as client:
        assert client.get("/metrics").status_code == 200
        assert client.get("/jobs").status_code == 401


def test_keys_see_only_their_jobs(services: Services, client: TestClient) -> None:
    _, alice = services.keys.create("alice")
    _, bob = services.keys.create("bob")
    job = client.post("/jobs", json={}, headers={"X-API-Key": alice}).json()["id"]
    assert client.get("/jobs", headers={"X-API-Key": bob}).json()["total"] == 0
    assert client.get(f"/jobs/{job}", headers={"X-API-Key": bob}).status_code == 404
    assert client.delete(f"/jobs/{job}", headers={"X-API-Key": bob}).status_code == 404
    assert client.get(f"/jobs/{job}", headers={"X-API-Key": alice}).status_code == 200


def test_owner_dependency_override(services: Services, scene_zip: bytes) -> None:
    """Routers take the owner from one dependency: overriding it acts as any key."""
    app = create_app(services=services, maintenance=False)
    with TestClient(app, client=LOCAL_CLIENT) as client:
        app.dependency_overrides[get_owner] = lambda: "alice"
        job = client.post("/jobs", json={}).json()["id"]
        app.dependency_overrides[get_owner] = lambda: "bob"
        assert client.get(f"/jobs/{job}").status_code == 404
        assert client.get("/jobs").json()["total"] == 0
        app.dependency_overrides.clear()
        assert client.get(f"/jobs/{job}").status_code == 404  # the local owner is not alice either
    assert services.store.get(job).owner == "alice"
