"""The client's error: what the service answered when it refused a request."""

from __future__ import annotations

from evpr.core.errors import EvprError


class LocalizerError(EvprError):
    """The service answered with an error (``status`` and the service's ``detail``)."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail
