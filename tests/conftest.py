"""Session fixtures: the default sample city, simulated once, and the sample written from it."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from pipelines.sample.generate import SampleOptions, write_sample
from pipelines.sample.simulate import simulate


@pytest.fixture(scope="session")
def sample_options(tmp_path_factory) -> SampleOptions:
    """The defaults of ``make sample``, written under a temporary root."""
    return replace(SampleOptions(), out=tmp_path_factory.mktemp("sample"))


@pytest.fixture(scope="session")
def sample_city(sample_options):
    return simulate(sample_options.simulation())


@pytest.fixture(scope="session")
def sample_root(sample_city, sample_options):
    write_sample(sample_city, sample_options)
    return sample_options.out


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: on a shared 2-core machine a second intra-op thread costs far more than it gives."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
