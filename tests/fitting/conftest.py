"""Fixtures of the fitting tests: synthetic data of No.04 on a 0.5 m barrel."""

from __future__ import annotations

import pytest

from jaxrail import cli

SHORT = ["launcher.L_b=0.5"]
TRUTH = ["wear.K_w=0.075", "friction.lambda=0.008"]  # K_w x1.5, lambda x0.8 of M9


@pytest.fixture(scope="session")
def wear_files(tmp_path_factory):
    """Synthetic No.04 data of the perturbed truth on the short barrel, with
    the last probe at the muzzle and the front wear (10 um), by the CLI."""
    out = tmp_path_factory.mktemp("synth_wear")
    args = ["synth", "--example", "4", "--out", str(out), "--positions", "0.1:0.5:0.1", "--seed", "5"]
    for s in SHORT + TRUTH:
        args += ["--set", s]
    assert cli.main(args) == 0
    return out
