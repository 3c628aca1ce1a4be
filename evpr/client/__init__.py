"""Python client of the evpr service (httpx), sync and async.

>>> from evpr.client import Localizer
>>> with Localizer("http://127.0.0.1:8000") as loc:
...     result = loc.localize(stream)            # an EventStream, or events + sensor=(w, h)
...     print(result.location, result.matches[0])
"""

from evpr.client.localizer import (
    AsyncLocalizer,
    Localizer,
    LocalizerError,
    LocalizeResult,
    Location,
    Match,
    SequenceEstimate,
    SequenceMatch,
)
from evpr.client.track import TrackPoint, write_csv, write_geojson

__all__ = [
    "AsyncLocalizer",
    "LocalizeResult",
    "Localizer",
    "LocalizerError",
    "Location",
    "Match",
    "SequenceEstimate",
    "SequenceMatch",
    "TrackPoint",
    "write_csv",
    "write_geojson",
]
