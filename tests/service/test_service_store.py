"""The job store on SQLite and PostgreSQL: migrations, every transition, the claim guard,
attempts, idempotency keys and API keys."""

from __future__ import annotations

import hashlib
from datetime import UTC, datetime, timedelta

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import text

from api_schemas.jobs import JobStage, JobStatus
from service.errors import Conflict, IdempotencyMismatch, InvalidUpload, NotFound, PayloadTooLarge, Unauthorized
from service.store.db import Database
from service.store.jobstore import ArtifactEntry, ClaimOutcome, FileEntry, IllegalTransition, JobStore, LostClaim
from service.store.keystore import KeyStore
from service.store.tables import Base


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = datetime(2025, 1, 1, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


@pytest.fixture
def db(database_url: str):
    database = Database(database_url)
    database.migrate()
    yield database
    database.dispose()


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def store(db: Database, clock: Clock) -> JobStore:
    return JobStore(db, clock=clock)


def new_job(store: JobStore, job_id: str = "j1", owner: str = "k1", key: str | None = None, fp: str = "fp"):
    row, created = store.create(
        job_id=job_id,
        owner=owner,
        params={"num_depth": 16},
        idempotency_key=key,
        request_hash=fp,
        upload_ttl_seconds=60,
    )
    return row, created


def committed_job(store: JobStore, job_id: str = "j1", views: int = 3):
    new_job(store, job_id)
    store.add_file(
        job_id, "k1", FileEntry("pair.txt", 10, "a" * 64), max_files=10, max_upload_bytes=1000, upload_ttl_seconds=60
    )
    return store.commit(job_id, "k1", views_total=views, input_views=views)[0]


def test_migrations_create_exactly_the_declared_schema(db: Database) -> None:
    db.migrate()  # a second run is a no-op
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    assert diff == []


def test_upload_commit_claim_and_finish(store: JobStore, clock: Clock) -> None:
    row, created = new_job(store)
    assert created and row.status == JobStatus.uploading and row.expires_at == clock.now + timedelta(seconds=60)
    assert store.add_file(
        "j1", "k1", FileEntry("pair.txt", 10, "a" * 64), max_files=10, max_upload_bytes=100, upload_ttl_seconds=60
    )
    # The same path again replaces the file: no new file, the size is updated.
    assert not store.add_file(
        "j1", "k1", FileEntry("pair.txt", 20, "b" * 64), max_files=10, max_upload_bytes=100, upload_ttl_seconds=60
    )
    job = store.get("j1")
    assert (job.input_files, job.input_bytes) == (1, 20)
    clock.advance(5)
    job, changed = store.commit("j1", "k1", views_total=3, input_views=3)
    assert changed and job.status == JobStatus.queued and job.expires_at is None
    assert job.timings["upload_seconds"] == pytest.approx(5)
    assert store.commit("j1", "k1", views_total=3, input_views=3)[1] is False  # idempotent

    claim = store.claim("j1", "w1", max_attempts=3, stale_after_seconds=10)
    assert claim.outcome == ClaimOutcome.claimed and claim.attempt == 1
    assert store.get("j1").stage == JobStage.prepare
    entry = ArtifactEntry("depths/00000000.pfm", "depth", "jobs/j1/output/depths/00000000.pfm", 5, "c" * 64, 0)
    job = store.record_view("j1", "w1", view_id=0, seconds=2.0, attempt=1, artifacts=[entry])
    assert job.views_done == 1 and 2.0 < job.percent < 85.0
    assert job.timings["mean_view_seconds"] == pytest.approx(2.0)
    clock.advance(1)
    job = store.finish("j1", "w1", JobStatus.succeeded, retention_seconds=100)
    assert job.status == JobStatus.succeeded and job.percent == 100.0
    assert job.expires_at == clock.now + timedelta(seconds=100)
    assert [a.name for a in store.artifacts("j1")] == ["depths/00000000.pfm"]
    messages = [line.message for line in store.logs("j1", 0, 100)]
    assert messages[0] == "job created" and messages[-1] == "succeeded"
    assert [line.seq for line in store.logs("j1", 0, 100)] == list(range(len(messages)))


def test_percent_never_goes_down(store: JobStore) -> None:
    committed_job(store)
    store.claim("j1", "w1", max_attempts=3, stale_after_seconds=10)
    high = store.set_stage("j1", "w1", JobStage.fusion, 0.5).percent
    low = store.set_stage("j1", "w1", JobStage.depth, 0.0).percent
    assert low == high == pytest.approx(90.0)


def test_eta_from_the_measured_view_times(store: JobStore, clock: Clock) -> None:
    from service.jobs import job_view

    def eta(job_id: str = "j1", after: float = 0.0) -> float | None:
        when = clock.now + timedelta(seconds=after)
        return job_view(store.get(job_id), store.fusion_seconds_per_view(), now=when).eta_seconds

    # An earlier job of 3 views needed 3 + 1.5 + 1.5 s after its depth maps: 2 s per view.
    committed_job(store, "old")
    store.claim("old", "w0", max_attempts=3, stale_after_seconds=10)
    store.finish(
        "old", "w0", JobStatus.succeeded, retention_seconds=100, fusion_seconds=3.0, metrics_seconds=1.5,
        store_seconds=1.5,
    )  # fmt: skip
    assert store.fusion_seconds_per_view() == pytest.approx(2.0)
    assert eta("old") == 0.0

    committed_job(store, "j1", views=3)
    assert eta() is None  # queued
    store.claim("j1", "w1", max_attempts=3, stale_after_seconds=10)
    assert eta() is None  # running, no view measured yet
    clock.advance(30)
    store.record_view("j1", "w1", view_id=0, seconds=4.0, attempt=1, artifacts=[])
    # 2 views left at 4 s, plus 2 s per view for fusion, metrics and store.
    assert eta() == pytest.approx(2 * 4.0 + 3 * 2.0)
    assert eta(after=1.5) == pytest.approx(2 * 4.0 - 1.5 + 6.0)  # counts down while a view runs
    assert eta(after=60) == pytest.approx(1 * 4.0 + 6.0)  # never below the views not started
    clock.advance(2)
    store.record_view("j1", "w1", view_id=1, seconds=2.0, attempt=1, artifacts=[])
    assert eta() == pytest.approx(1 * 3.0 + 6.0)  # the mean of the measured views
    store.record_view("j1", "w1", view_id=2, seconds=3.0, attempt=1, artifacts=[])
    assert eta(after=5) == pytest.approx(6.0)
    store.set_stage("j1", "w1", JobStage.fusion)
    assert eta() == pytest.approx(6.0)
    store.finish("j1", "w1", JobStatus.succeeded, retention_seconds=100)
    assert eta() == 0.0


def test_eta_is_unknown_without_finished_jobs_after_the_depth_stage(store: JobStore) -> None:
    from service.jobs import job_view

    committed_job(store, "j1", views=2)
    store.claim("j1", "w1", max_attempts=3, stale_after_seconds=10)
    store.record_view("j1", "w1", view_id=0, seconds=5.0, attempt=1, artifacts=[])
    assert job_view(store.get("j1"), None, now=store.get("j1").updated_at).eta_seconds == pytest.approx(5.0)
    store.set_stage("j1", "w1", JobStage.fusion)
    assert job_view(store.get("j1"), None).eta_seconds is None


def test_claim_guard_makes_a_second_delivery_harmless(store: JobStore, clock: Clock) -> None:
    committed_job(store)
    assert store.claim("j1", "w1", max_attempts=3, stale_after_seconds=10).outcome == ClaimOutcome.claimed
    # A duplicate delivery while w1's heartbeat is fresh: busy, no attempt counted.
    assert store.claim("j1", "w2", max_attempts=3, stale_after_seconds=10).outcome == ClaimOutcome.busy
    assert store.get("j1").attempts == 1
    # w1 dies: after the stale time the job is resumed by w2, attempt 2; w1 can no longer write.
    clock.advance(11)
    claim = store.claim("j1", "w2", max_attempts=3, stale_after_seconds=10)
    assert claim.outcome == ClaimOutcome.claimed and claim.attempt == 2
    with pytest.raises(LostClaim):
        store.heartbeat("j1", "w1")
    store.finish("j1", "w2", JobStatus.succeeded, retention_seconds=10)
    assert store.claim("j1", "w3", max_attempts=3, stale_after_seconds=10).outcome == ClaimOutcome.finished
    assert store.claim("missing", "w3", max_attempts=3, stale_after_seconds=10).outcome == ClaimOutcome.gone


def test_a_job_that_keeps_killing_workers_fails_after_max_attempts(store: JobStore, clock: Clock) -> None:
    committed_job(store)
    for attempt in (1, 2):
        assert store.claim("j1", f"w{attempt}", max_attempts=2, stale_after_seconds=10).attempt == attempt
        clock.advance(11)
    claim = store.claim("j1", "w3", max_attempts=2, stale_after_seconds=10)
    assert claim.outcome == ClaimOutcome.finished
    job = store.get("j1")
    assert job.status == JobStatus.failed
    assert "started 2 times" in job.error and "out of memory" in job.error


def test_reconciler_requeues_stalled_then_fails(store: JobStore, clock: Clock) -> None:
    committed_job(store)
    store.claim("j1", "w1", max_attempts=2, stale_after_seconds=10)
    assert store.stalled(10) == []
    clock.advance(11)
    assert store.stalled(10) == ["j1"]
    assert store.requeue_stalled("j1", stale_after_seconds=10, max_attempts=2) == JobStatus.queued
    assert store.get("j1").status == JobStatus.queued and store.unenqueued() == ["j1"]
    store.claim("j1", "w2", max_attempts=2, stale_after_seconds=10)
    clock.advance(11)
    assert store.requeue_stalled("j1", stale_after_seconds=10, max_attempts=2) == JobStatus.failed


def test_cancel_in_each_status(store: JobStore) -> None:
    new_job(store, "up")
    assert store.request_cancel("up", "k1", retention_seconds=10).status == JobStatus.canceled
    committed_job(store, "q")
    assert store.request_cancel("q", "k1", retention_seconds=10).status == JobStatus.canceled
    committed_job(store, "r")
    store.claim("r", "w1", max_attempts=3, stale_after_seconds=10)
    job = store.request_cancel("r", "k1", retention_seconds=10)
    assert job.status == JobStatus.running and job.cancel_requested and store.cancel_requested("r")
    assert store.finish("r", "w1", JobStatus.canceled, retention_seconds=10).status == JobStatus.canceled
    with pytest.raises(Conflict, match="already canceled"):
        store.request_cancel("r", "k1", retention_seconds=10)
    # A queued job canceled before a worker got it is not run.
    committed_job(store, "q2")
    store.request_cancel("q2", "k1", retention_seconds=10)
    assert store.claim("q2", "w1", max_attempts=3, stale_after_seconds=10).outcome == ClaimOutcome.finished


def test_release_hands_a_job_back_without_counting_an_attempt(store: JobStore) -> None:
    committed_job(store)
    store.claim("j1", "w1", max_attempts=3, stale_after_seconds=10)
    job = store.release("j1", "w1", "shutting down")
    assert job.status == JobStatus.queued and job.attempts == 0


def test_owner_isolation_and_deletion(store: JobStore) -> None:
    new_job(store, "mine", owner="k1")
    with pytest.raises(NotFound):
        store.get("mine", "k2")
    with pytest.raises(NotFound):
        store.request_cancel("mine", "k2", retention_seconds=10)
    assert store.list("k2", None, 10, 0) == ([], 0)
    store.mark_deleted("mine", "k1")
    with pytest.raises(NotFound):
        store.get("mine", "k1")
    assert [r.id for r in store.expired()] == ["mine"]


def test_limits_of_uploads(store: JobStore) -> None:
    new_job(store)
    store.add_file("j1", "k1", FileEntry("a", 60, "a" * 64), max_files=2, max_upload_bytes=100, upload_ttl_seconds=9)
    with pytest.raises(PayloadTooLarge, match="above the limit of 100 bytes"):
        store.add_file(
            "j1", "k1", FileEntry("b", 41, "b" * 64), max_files=2, max_upload_bytes=100, upload_ttl_seconds=9
        )
    store.add_file("j1", "k1", FileEntry("b", 40, "b" * 64), max_files=2, max_upload_bytes=100, upload_ttl_seconds=9)
    with pytest.raises(InvalidUpload, match="limit is 2"):
        store.add_file("j1", "k1", FileEntry("c", 0, "c" * 64), max_files=2, max_upload_bytes=100, upload_ttl_seconds=9)
    store.commit("j1", "k1", views_total=2, input_views=2)
    with pytest.raises(Conflict, match="only be added while it is uploading"):
        store.add_file("j1", "k1", FileEntry("d", 1, "d" * 64), max_files=9, max_upload_bytes=999, upload_ttl_seconds=9)


def test_idempotency_keys(store: JobStore) -> None:
    first, created = new_job(store, "a", key="key-1", fp="same")
    again, created_again = new_job(store, "b", key="key-1", fp="same")
    assert created and not created_again and again.id == first.id == "a"
    with pytest.raises(IdempotencyMismatch, match="different request"):
        new_job(store, "c", key="key-1", fp="other")
    # Keys are per owner.
    assert new_job(store, "d", owner="k2", key="key-1", fp="other")[1]


def test_abandoned_upload_expires(store: JobStore, clock: Clock) -> None:
    new_job(store)
    clock.advance(61)
    assert [r.id for r in store.expired()] == ["j1"]
    assert store.expire_uploading("j1")
    assert store.get("j1").status == JobStatus.failed
    store.purge("j1")
    assert not store.exists("j1")


def test_api_keys_are_stored_hashed(db: Database, clock: Clock) -> None:
    keys = KeyStore(db, clock=clock)
    assert not keys.any_exist()
    row, secret = keys.create("ci")
    assert secret.startswith(f"nr2_{row.id}_") and secret.split("_", 2)[2] not in row.secret_sha256
    # What the database holds: the SHA-256 of the secret, and the secret nowhere.
    with db.read() as session:
        stored = [tuple(r) for r in session.execute(text("SELECT * FROM api_keys")).all()]
    assert row.secret_sha256 == hashlib.sha256(secret.split("_", 2)[2].encode()).hexdigest()
    assert len(stored) == 1 and row.secret_sha256 in stored[0]
    assert not any(secret.split("_", 2)[2] in str(value) for value in stored[0])
    assert keys.any_exist() and keys.verify(secret).id == row.id
    with pytest.raises(Unauthorized, match="not valid"):
        keys.verify(secret[:-2] + "xx")
    with pytest.raises(Unauthorized, match="malformed"):
        keys.verify("hello")
    keys.revoke(row.id)
    with pytest.raises(Unauthorized, match="revoked"):
        keys.verify(secret)
    assert keys.any_exist()  # revoking the last key does not open the service
    with pytest.raises(NotFound):
        keys.revoke("nope")


def test_an_illegal_transition_raises_a_typed_error_naming_the_job_and_both_states(store: JobStore) -> None:
    new_job(store)
    with pytest.raises(IllegalTransition, match="job j1: illegal transition uploading -> succeeded") as caught:
        with store.db.write() as session:
            store._move(store._lock(session, "j1"), JobStatus.succeeded, store.clock())
    assert (caught.value.job_id, caught.value.current, caught.value.target) == (
        "j1",
        JobStatus.uploading,
        JobStatus.succeeded,
    )
    assert store.get("j1").status == JobStatus.uploading  # the transaction was rolled back
