from __future__ import annotations

from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parent.parent.parent / "shared" / "fixtures"

# Property tests judge results, never speed: no per-example deadline and no "too slow" health check,
# so a loaded or slow machine does not fail them.
# The training venv runs only the model tests and has no hypothesis.
try:
    from hypothesis import HealthCheck, settings
except ImportError:
    pass
else:
    settings.register_profile("semmap", deadline=None, suppress_health_check=[HealthCheck.too_slow])
    settings.load_profile("semmap")


@pytest.fixture(scope="session")
def fixtures() -> Path:
    if not FIXTURES.is_dir():
        pytest.fail(f"real-data fixtures missing: expected {FIXTURES} (../shared/fixtures beside the repository)")
    return FIXTURES


@pytest.fixture(scope="session", autouse=True)
def _private_user_data(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The default database lives in the user's data directory: tests (and the commands they run) get their own,
    so nothing a test writes there outlives the run or meets a user's real maps."""
    import os

    os.environ["XDG_DATA_HOME"] = str(tmp_path_factory.mktemp("user-data"))
