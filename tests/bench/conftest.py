"""A trained flow run shared by the bench tests of one session (training it takes a few seconds)."""

from pathlib import Path

import pytest

from tests.bench._runs import train_flow_run


@pytest.fixture(scope="session")
def flow_run(tmp_path_factory) -> Path:
    return train_flow_run(tmp_path_factory.mktemp("bench_runs"), "flow")
