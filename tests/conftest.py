"""Shared fixtures: the four presets, batch shapes that collide with the dimensions 2, 3 and 4."""

import pytest
import torch

from fingerik_torch import PRESETS

BATCH_SHAPES = [(), (7,), (3, 4), (2, 3, 4)]
SPECS = list(PRESETS.values())


def cuda(test):
    """Mark a test as needing CUDA (selected by ``-m cuda``) and skip it without a GPU."""
    return pytest.mark.cuda(pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")(test))


@pytest.fixture(params=SPECS, ids=lambda spec: spec.name)
def spec(request):
    return request.param


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(20140101)


@pytest.fixture(scope="module")
def one_thread():
    """Run a module single-threaded: on a loaded 2-core machine, small parallel regions wait for a time slice."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
