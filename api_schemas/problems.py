"""Problem details (RFC 9457): the body of every error response, ``application/problem+json``."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_BASE = "https://nr2.dev/problems/"
"""``type`` URIs are ``PROBLEM_BASE + slug``; the slug names the kind of problem."""


class FieldProblem(BaseModel):
    """One invalid input value."""

    loc: list[str | int] = Field(description="Where the value is, e.g. ['params', 'num_depth'].")
    msg: str
    type: str | None = None


class Problem(BaseModel):
    """An error: a stable ``type``, a short ``title``, the HTTP ``status`` and a ``detail`` naming
    what is wrong (the file, the line, the value)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="URI of the kind of problem.")
    title: str
    status: int
    detail: str
    instance: str | None = Field(None, description="The request path.")
    errors: list[FieldProblem] | None = Field(None, description="Invalid values, for validation problems.")
