"""A tiny untrained checkpoint (as tests/deploy builds it): the eval runs, it does not have to succeed."""

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    from flowkit.model import ContactFlowGenerator, Normalization
    from flowkit.model.checkpoint import LATEST_FILE, write_model_files
    from flowkit.train.synthetic import tiny_model_config

    torch.manual_seed(0)
    model = ContactFlowGenerator(tiny_model_config(cloud_tokens=16),
                                 Normalization(mean=(0, 0, 0, 0.3), std=(0.002, 0.002, 0.002, 0.3))).eval()
    run = tmp_path_factory.mktemp("run")
    write_model_files(run / "checkpoints" / "step_000001", model)
    (run / "checkpoints" / LATEST_FILE).write_text("step_000001\n")
    return run
