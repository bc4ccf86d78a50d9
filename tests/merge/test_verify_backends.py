"""verify.registration: KISS-Matcher as verify backend, alone or where the learned path fails."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gmld_logs.cli.main import main
from gmld_logs.cli.merge_cmd import load_merge_config
from gmld_logs.errors import ConfigError
from gmld_logs.stages.verify import run_verify, verification_path
from gmld_logs.stages.verify_backends import backend
from gmld_logs.tables import matrices_from_column, read_table
from tests.merge.test_verify import METHOD, Scene, _errors, build_scene

ROOT = Path(__file__).resolve().parents[2]
TRUE_PAIRS = [(0, 0), (1, 1), (2, 2), (3, 3)]  # (0, 4) lies in another city


@pytest.fixture(scope="module")
def hopeless(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Descriptors that match nothing: the learned path registers no candidate."""
    return build_scene(tmp_path_factory.mktemp("backends"), share=0.0)


def _verify(scene: Scene, registration: str) -> dict[tuple[int, int], tuple[str, str, float]]:
    """A verify run configured as a user would (merge config, ``verify.registration``):
    per candidate its reason, initial guess and translation error against the truth."""
    overrides = {"verify": {"registration": registration, "pcm": False, "initial_guesses": ["svd"]}}
    cfg = load_merge_config(ROOT / "pipelines" / "merge.yaml", overrides).verify
    summary = run_verify(scene.work, ["A", "B"], cfg, METHOD)
    out = read_table("verification", verification_path(scene.work, "A", "B", METHOD))
    T = matrices_from_column(out["T_a_b"])
    rows = zip(
        out["keyframe_a"].to_pylist(),
        out["keyframe_b"].to_pylist(),
        out["reason"].to_pylist(),
        out["initial_guess"].to_pylist(),
        strict=True,
    )
    fates = {}
    for k, (ka, kb, reason, guess) in enumerate(rows):
        te = _errors(T[k], scene.truth[(ka, kb)])[0] if np.isfinite(T[k]).all() else np.inf
        fates[(ka, kb)] = (reason, guess, te)
    assert summary.accepted_by.get("kiss_matcher", 0) == sum(
        reason == "accepted" and guess == "kiss_matcher" for reason, guess, _ in fates.values()
    )
    return fates


@pytest.mark.parametrize("registration", ["kiss-matcher", "both"])
def test_kiss_matcher_registers_what_the_learned_path_cannot(
    hopeless: Scene, registration: str
) -> None:
    learned = _verify(hopeless, "gmld")
    assert not any(reason == "accepted" for reason, _, _ in learned.values())
    fates = _verify(hopeless, registration)
    for pair in TRUE_PAIRS:
        reason, guess, te = fates[pair]
        assert (reason, guess) == ("accepted", "kiss_matcher"), pair
        assert te < 0.05
    assert fates[(0, 4)][0] != "accepted"


def test_both_keeps_the_learned_result_where_it_passes(tmp_path: Path) -> None:
    good = build_scene(tmp_path, share=0.3)  # the learned path registers the true pairs
    fates = _verify(good, "both")
    for pair in TRUE_PAIRS:
        assert fates[pair][:2] == ("accepted", "svd"), pair


def test_a_bad_registration_value_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("merge:\n  verify:\n    registration: kiss\n")
    with pytest.raises(ConfigError, match=r"verify\.registration"):
        load_merge_config(bad, {})
    code = main(
        ["merge", str(tmp_path / "a.mcap"), "-o", str(tmp_path / "out"), "--config", str(bad)]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "bad.yaml" in err and "verify.registration" in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match=r"verify\.registration 'kiss'"):
        backend("kiss")
