"""A tiny untrained checkpoint (as tests/deploy builds it): the eval runs, it does not have to succeed."""

import pytest

from flowkit.testing.checkpoints import write_tiny_checkpoint


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("run"))
