"""Dependencies of the routers, as ``Annotated`` aliases. Tests override ``get_services`` (or build
the app with services of their own)."""

from __future__ import annotations

import ipaddress
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.context import Services
from service.errors import Unauthorized
from service.settings import Settings

LOCAL_OWNER = "local"
"""Owner of the jobs made while no API key exists (the embedded single-machine mode)."""

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="An API key from `nr2 keys create`.")
bearer = HTTPBearer(auto_error=False, description="The same API key as a bearer token.")


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_settings_dep(services: ServicesDep) -> Settings:
    return services.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


def _is_loopback(host: str | None) -> bool:
    if host is None:
        return False
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def get_owner(
    request: Request,
    services: ServicesDep,
    api_key: Annotated[str | None, Security(api_key_header)] = None,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)] = None,
) -> str:
    """The owner of the request: the id of its API key, or ``local`` while no key exists and the
    client is on this machine.

    Raises:
        Unauthorized: keys exist and none (or a bad one) was sent; or no key exists and the client
            is remote.
    """
    presented = api_key or (credentials.credentials if credentials is not None else None)
    if presented:
        return services.keys.verify(presented).id
    if services.keys.any_exist():
        raise Unauthorized("this server requires an API key: send it in the X-API-Key header")
    client = request.client.host if request.client else None
    if not _is_loopback(client):
        raise Unauthorized(
            f"no API key exists on this server, so it only serves clients on its own machine (you are {client}); "
            "create a key with `nr2 keys create NAME` and send it in the X-API-Key header"
        )
    return LOCAL_OWNER


OwnerDep = Annotated[str, Depends(get_owner)]


def get_metrics_owner(request: Request, services: ServicesDep) -> str | None:
    """/metrics needs a key like any route, unless ``public_metrics`` is set; the owner whose jobs
    it counts (None: a public scrape, every job)."""
    if services.settings.public_metrics:
        return None
    return get_owner(
        request,
        services,
        request.headers.get("x-api-key"),
        _bearer_of(request.headers.get("authorization")),
    )


def _bearer_of(header: str | None) -> HTTPAuthorizationCredentials | None:
    if header and header.lower().startswith("bearer "):
        return HTTPAuthorizationCredentials(scheme="Bearer", credentials=header[7:].strip())
    return None
