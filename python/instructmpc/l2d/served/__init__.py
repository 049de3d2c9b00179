"""Served language models: the L2D scored by an OpenAI-compatible completions server over HTTP.

The implementation is in :mod:`.backend`; this package keeps every name that
``instructmpc.l2d.served`` exported.
"""

from .backend import (
    AdapterFallbackWarning,
    AdapterUnsupportedError,
    CandidateMissingError,
    MalformedResponseError,
    ServedBackend,
    ServedSettings,
    ServerCapabilityError,
    ServerError,
    ServerHTTPError,
    ServerKind,
    ServerStartError,
    ServerTimeoutError,
    ServerUnreachableError,
    backend_from_url,
    is_server_url,
    push_adapter,
)

__all__ = [
    "AdapterFallbackWarning",
    "AdapterUnsupportedError",
    "CandidateMissingError",
    "MalformedResponseError",
    "ServedBackend",
    "ServedSettings",
    "ServerCapabilityError",
    "ServerError",
    "ServerHTTPError",
    "ServerKind",
    "ServerStartError",
    "ServerTimeoutError",
    "ServerUnreachableError",
    "backend_from_url",
    "is_server_url",
    "push_adapter",
]
