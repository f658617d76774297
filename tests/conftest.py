"""Session fixtures: the default sample city, simulated once, and the sample written from it."""

from __future__ import annotations

from dataclasses import replace

import pytest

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
