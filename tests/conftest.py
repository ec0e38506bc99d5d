"""Fixtures shared across test modules."""

import numpy as np
import pytest


@pytest.fixture(scope="session")
def default_model_arrays():
    """The free default body model, built once per test session (SMPL-layout arrays)."""
    from stages.body.build_default import BodyModelParams, build_default_model

    return build_default_model(BodyModelParams())


@pytest.fixture
def rng():
    return np.random.default_rng(0)
