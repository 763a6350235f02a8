"""``nr2 serve`` (the API), ``nr2 worker`` (a Celery worker) and ``nr2 keys create|list|revoke``."""

from __future__ import annotations

import ipaddress
import socket

import typer
from pydantic import ValidationError

from nr2_cli.errors import EXIT_CONFIG, register_errors
from nr2_cli.output import emit_json, info, result
from service.errors import NotFound, ServiceConfigError, ServiceError
from service.settings import QueueKind, Settings, get_settings, redacted_url

LOCAL_OWNER = "local"
"""The owner of jobs submitted while no key existed (``service.api.deps.LOCAL_OWNER``)."""

EXIT_SERVICE = 20
EXIT_NOT_FOUND = 21

register_errors(
    [
        (ServiceConfigError, EXIT_CONFIG, "bad service configuration"),
        (NotFound, EXIT_NOT_FOUND, "not found"),
        (ServiceError, EXIT_SERVICE, "service error"),
    ]
)

keys_app = typer.Typer(
    help="API keys: jobs belong to a key; once a key exists every request needs one.", no_args_is_help=True
)


def load_settings(**overrides: object) -> Settings:
    """The ``NR2_*`` settings with command-line overrides (None values ignored).

    Raises:
        ServiceConfigError: naming each invalid variable.
    """
    try:
        base = get_settings()
        values = {k: v for k, v in overrides.items() if v is not None}
        return Settings(**(base.model_dump() | values)) if values else base
    except ValidationError as exc:
        problems = "; ".join(
            f"NR2_{str(e['loc'][0]).upper() if e['loc'] else '?'}: {e['msg']}" for e in exc.errors(include_url=False)
        )
        raise ServiceConfigError(f"invalid settings: {problems}") from None


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _key_store(settings: Settings):  # noqa: ANN202 - service.store.keystore.KeyStore
    from service.store.db import Database
    from service.store.keystore import KeyStore

    db = Database(settings.resolved_database_url)
    db.migrate()
    return KeyStore(db)


def serve_cmd(
    host: str | None = typer.Option(None, help="Address to bind (default NR2_HOST, 127.0.0.1)."),
    port: int | None = typer.Option(None, help="Port (default NR2_PORT, 8000)."),
    queue: QueueKind | None = typer.Option(None, help="inprocess (embedded, default) or celery (NR2_QUEUE)."),
) -> None:
    """Start the HTTP API. Defaults are the embedded single machine: SQLite, a local object folder,
    jobs run in this process, bound to localhost and open without a key until one is created."""
    import uvicorn

    from service.api.app import create_app
    from service.logs import configure_logging

    settings = load_settings(host=host, port=port, queue=queue)
    configure_logging(settings.log_level, settings.log_json)
    if not _is_loopback(settings.host) and not _key_store(settings).any_exist():
        info(
            f"warning: binding {settings.host} with no API key: clients on other machines are refused until "
            "a key exists (nr2 keys create NAME)"
        )
    info(f"nr2 API on http://{settings.host}:{settings.port} (queue {settings.queue})")
    executor = None
    if settings.queue == QueueKind.inprocess:
        from worker.inprocess import inprocess_executor

        executor = inprocess_executor
    app = create_app(settings, executor=executor)
    uvicorn.run(app, host=settings.host, port=settings.port, log_config=None, access_log=True)


def worker_cmd(
    concurrency: int = typer.Option(1, min=1, help="Jobs at once (one per GPU: each child loads the model)."),
    hostname: str | None = typer.Option(None, help="Celery node name (default nr2@HOST)."),
) -> None:
    """Start a Celery worker for depth jobs (queue NR2_CELERY_QUEUE on NR2_BROKER_URL)."""
    from worker.celery_app import make_celery
    from worker.engine import threads_per_job

    settings = load_settings()
    settings = settings.model_copy(update={"torch_threads": threads_per_job(settings.torch_threads, concurrency)})
    celery = make_celery(settings)
    info(f"nr2 worker on {redacted_url(settings.broker_url)} queue {settings.celery_queue}, concurrency {concurrency}")
    celery.worker_main(
        [
            "worker",
            f"--concurrency={concurrency}",
            "--pool=prefork",
            f"--queues={settings.celery_queue}",
            f"--hostname={hostname or 'nr2@' + socket.gethostname()}",
            f"--loglevel={settings.log_level}",
            "--without-gossip",
            "--without-mingle",
        ]
    )


def _key_dict(row: object, secret: str | None = None) -> dict[str, object]:
    from api_schemas.keys import ApiKey, ApiKeyCreated

    data = {k: getattr(row, k) for k in ApiKey.model_fields}
    if secret is not None:
        return ApiKeyCreated(**data, key=secret).model_dump(mode="json")
    return ApiKey(**data).model_dump(mode="json")


@keys_app.command("create")
def keys_create(
    name: str = typer.Argument(..., help="Who or what the key is for."),
    as_json: bool = typer.Option(False, "--json", help="Print the key as JSON."),
) -> None:
    """Create a key and print it once (only its hash is stored)."""
    store = _key_store(load_settings())
    try:
        row, secret = store.create(name)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="NAME") from None
    if as_json:
        emit_json(_key_dict(row, secret))
        return
    result(secret)
    info(f"created key {row.id} ({row.name}); store it now, it is not shown again")
    _warn_about_local_jobs(row.id)


def _job_store():  # noqa: ANN202 - service.store.jobstore.JobStore
    from service.store.db import Database
    from service.store.jobstore import JobStore

    db = Database(load_settings().resolved_database_url)
    db.migrate()
    return JobStore(db)


def _warn_about_local_jobs(key_id: str) -> None:
    """Jobs submitted before the first key belong to ``local``, which no key sees."""
    hidden = _job_store().count_owned(LOCAL_OWNER)
    if hidden:
        info(
            f"warning: {hidden} job(s) submitted without a key (owner {LOCAL_OWNER!r}) are hidden from every key "
            f"now; give them to this key with `nr2 keys adopt {key_id}`"
        )


@keys_app.command("list")
def keys_list(as_json: bool = typer.Option(False, "--json", help="Print the keys as JSON.")) -> None:
    """List keys (never their secrets)."""
    rows = _key_store(load_settings()).list()
    if as_json:
        emit_json([_key_dict(r) for r in rows])
        return
    if not rows:
        info("no API keys: the API serves clients on this machine without a key")
    for r in rows:
        state = f"revoked {r.revoked_at:%Y-%m-%d %H:%M}" if r.revoked_at else "active"
        used = f"last used {r.last_used_at:%Y-%m-%d %H:%M}" if r.last_used_at else "never used"
        result(f"{r.id}  {r.name}  created {r.created_at:%Y-%m-%d %H:%M}  {state}  {used}")


@keys_app.command("revoke")
def keys_revoke(
    key_id: str = typer.Argument(..., help="The key's id (from nr2 keys list)."),
    as_json: bool = typer.Option(False, "--json", help="Print the key as JSON."),
) -> None:
    """Revoke a key: its requests are refused from now on."""
    store = _key_store(load_settings())
    row = store.revoke(key_id)
    if not any(k.revoked_at is None for k in store.list()):
        info(
            "warning: no active key is left: the server now refuses every request (revoked keys keep it "
            "closed, it does not fall back to serving without a key); create one with `nr2 keys create NAME` "
            f"and give it the jobs of {row.id} with `nr2 keys adopt NEW_ID --from {row.id}`"
        )
    if as_json:
        emit_json(_key_dict(row))
        return
    result(f"revoked {row.id} ({row.name})")


@keys_app.command("adopt")
def keys_adopt(
    key_id: str = typer.Argument(..., help="The key that gets the jobs (from nr2 keys list)."),
    source: str = typer.Option(
        LOCAL_OWNER, "--from", help="Whose jobs: 'local' (submitted before any key existed) or a revoked key's id."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Give the jobs of another owner to a key: those submitted without a key, or a revoked key's."""
    keys = {k.id: k for k in _key_store(load_settings()).list()}
    target = keys.get(key_id)
    if target is None or target.revoked_at is not None:
        state = "is revoked" if target is not None else "does not exist"
        raise typer.BadParameter(
            f"key {key_id!r} {state}; adopt into an active key (nr2 keys list)", param_hint="KEY_ID"
        )
    if source != LOCAL_OWNER and source not in keys:
        raise typer.BadParameter(f"no key {source!r} and not {LOCAL_OWNER!r}", param_hint="--from")
    moved = _job_store().reassign_owner(source, key_id)
    if as_json:
        emit_json({"key": key_id, "from": source, "jobs": moved})
        return
    result(f"{moved} job(s) of {source} now belong to key {key_id} ({target.name})")


def register(app: typer.Typer) -> None:
    app.command("serve")(serve_cmd)
    app.command("worker")(worker_cmd)
    app.add_typer(keys_app, name="keys")
