"""What the commands write: ``--json PATH`` reports (``-``: stdout) and the landmark records they hold.

One rule for every command: ``--json PATH`` writes the report to PATH and says so; ``--json -`` prints it on
stdout, which then holds nothing else, so that ``semmap ... --json - | jq`` works: while such a command runs
(``json_on_stdout``), everything else it prints goes to stderr. Progress bars are on stderr anyway.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager, redirect_stdout
from pathlib import Path
from typing import Any, TextIO

_json_streams: list[TextIO] = []
"""The real stdout of each command running under :func:`json_on_stdout` (innermost last)."""


@contextmanager
def json_on_stdout() -> Iterator[None]:
    """Run a command whose ``--json`` is ``-``: its text goes to stderr, its JSON (:func:`write_json`) to stdout."""
    _json_streams.append(sys.stdout)
    try:
        with redirect_stdout(sys.stderr):
            yield
    finally:
        _json_streams.pop()


def write_json(path: str | None, payload: Any, default: Callable[[Any], Any] | None = None) -> None:
    """Write ``payload`` as indented JSON to ``path`` (creating its folder) and print where; ``-``: to stdout;
    None or empty: nowhere."""
    if not path:
        return
    text = json.dumps(payload, indent=2, default=default) + "\n"
    if path == "-":
        stream = _json_streams[-1] if _json_streams else sys.stdout
        stream.write(text)
        stream.flush()
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    print(f"wrote {p}")


def landmark_dict(lm: Any) -> dict[str, Any]:
    """An engine :class:`~engine.registration.Landmark` as the import commands' JSON records it: the shared
    landmark JSON (:func:`engine.registration.serialize.landmark_core`) with the registrar's observation count."""
    from engine.registration.serialize import landmark_core

    return {**landmark_core(lm), "n_observations": lm.n_observations}
