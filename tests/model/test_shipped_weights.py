"""The weights shipped in the package load strictly and reproduce their recorded figures."""

from __future__ import annotations

import pytest

from gmld_logs.model.describer import GmldDescriber, default_weights
from gmld_logs.model.reference import reference_figures


def test_shipped_weights_reproduce_their_reference_figures() -> None:
    path = default_weights()
    if not path.is_file():
        pytest.fail(f"no shipped weights at {path}")
    describer = GmldDescriber(path)
    recorded = describer.card["reference_sample"]
    found = reference_figures(describer)
    assert found["recall"] == recorded["recall"]
    assert found["mean_te_m"] == pytest.approx(recorded["mean_te_m"], abs=0.02)
    assert found["mean_re_deg"] == pytest.approx(recorded["mean_re_deg"], abs=0.05)
    assert describer.model.cfg.descriptor_dim == 256
    assert path.stat().st_size < 25e6
