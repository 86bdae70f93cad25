"""The claims table's verdicts on small hand-computed tables, and its place in docs/RESULTS.md."""
import json
import math

import pytest

from gmbcd_jax.experiments import claims


def test_welch_verdicts_match_the_hand_computed_t_tests():
    # a = 3,4,5 vs b = 0,1,2: t = 3 / sqrt(1/3 + 1/3) = 3.674 with 4 degrees of freedom, p = 0.01066
    assert claims.verdict([3, 4, 5], [0, 1, 2], 1) == ("reproduced", pytest.approx(0.010656, abs=1e-6))
    assert claims.verdict([0, 1, 2], [3, 4, 5], 1)[0] == "not reproduced"
    assert claims.verdict([0, 1, 2], [3, 4, 5], -1)[0] == "reproduced"
    # 1,2,3 against 0: t = 2 / (1 / sqrt(3)) = 3.464 with 2 degrees of freedom, p = 0.0371
    assert claims.verdict([1, 2, 3], None, 1) == ("reproduced", pytest.approx(0.037090, abs=1e-6))
    assert claims.verdict([3, 4, 5], [2, 4, 6], 1)[0] == "unclear"
    assert claims.verdict([3, 4, math.nan], [0, 1, 2], 1) == ("unclear", pytest.approx(math.nan, nan_ok=True))
    assert claims.verdict([], [0, 1, 2], 1)[0] == "not measured"
    assert claims.combined(["reproduced", "reproduced"]) == "reproduced"
    assert claims.combined(["reproduced", "unclear"]) == "unclear"
    assert claims.combined(["unclear", "not reproduced"]) == "not reproduced"
    assert claims.combined(["not measured", "reproduced"]) == "unclear"
    assert claims.combined(["not measured"] * 2) == "not measured"


def _abrupt_leg(root, preset="thesis"):
    """abrupt_leg with game_mbcd (3 seeds) and mbcd, pal (2 seeds): drop 0,1,2 vs 3,4,5..."""
    run = lambda drop, rec, pre, final: {"drop": [drop], "recovery_steps": [rec], "pre_change_level": [pre],
                                         "final_return": final, "mean_return_per_context": [0, 0], "auc": 0}
    per_seed = {"game_mbcd": {str(s): run(s, 1000, -100, -100) for s in range(3)},
                "mbcd": {str(s): run(3 + s, None, -100, -100) for s in range(2)},
                "pal": {str(s): run(3 + s, 2000, -100, -200 - s) for s in range(3)}}
    d = root / "abrupt_leg"
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps({"preset": preset, "per_seed": per_seed, "changes": [
        {"step": 30000, "post_context": 1, "post_end": 60000}]}))
    (d / "experiment.json").write_text(json.dumps({"cards": {a: {s: "H100" for s in r} for a, r in per_seed.items()}}))


def test_rows_test_each_measure_and_say_unclear_below_three_seeds(tmp_path):
    _abrupt_leg(tmp_path)
    rows = {r[2]: r for r in claims.rows(tmp_path, "thesis")}
    drop = rows["`abrupt_leg` drop: game_mbcd < pal"]
    assert drop[3:] == ["reproduced", "game_mbcd 1.0 ± 0.8 (n=3) vs pal 4.0 ± 0.8 (n=3)", "0.0107", "thesis", "H100"]
    assert rows["`abrupt_leg` drop: game_mbcd < mbcd"][3:5] == ["unclear", "game_mbcd 1.0 ± 0.8 (n=3) vs mbcd 3.5 ± 0.5 (n=2)"]
    # not recovered counts as the 30,000 steps to the context's end
    assert "mbcd 30000.0 ± 0.0 (n=2)" in rows["`abrupt_leg` recovery_steps: game_mbcd < mbcd"][4]
    assert rows["`abrupt_leg` transfer: pal < 0"][3:5] == ["reproduced", "pal -101.0 ± 0.8 (n=3)"]
    claim = next(r for r in claims.rows(tmp_path, "thesis") if r[0].startswith("Smaller drop"))
    assert claim[1] == "unclear"  # mbcd has 2 seeds
    assert rows["`stationary` auc: game_mbcd > mbcd"][3:] == ["not measured", "-", "-", "-", "-"]
    assert {r[3] for r in claims.rows(tmp_path, "quick")} == {"not measured"}  # another preset's runs


def test_write_replaces_only_the_text_between_the_markers(tmp_path):
    _abrupt_leg(tmp_path / "res")
    doc = tmp_path / "RESULTS.md"
    doc.write_text(f"# Results\nbefore\n{claims.START}\nold table\n{claims.END}\nafter\n")
    claims.write(doc, tmp_path / "res", "thesis")
    once = doc.read_text()
    assert once.startswith(f"# Results\nbefore\n{claims.START}\n| thesis claim") and once.endswith(f"{claims.END}\nafter\n")
    assert "old table" not in once and claims.RULE in once
    claims.write(doc, tmp_path / "res", "thesis")
    assert doc.read_text() == once
    doc.write_text("no markers")
    with pytest.raises(ValueError, match="markers"):
        claims.write(doc, tmp_path / "res", "thesis")


def test_the_committed_claims_table_is_up_to_date():
    from gmbcd_jax import jobs
    fields, _ = jobs.read_plan()
    root = jobs.STUDY_DIR.parent
    text = (root / "docs" / "RESULTS.md").read_text()
    assert text.split(claims.START)[1].split(claims.END)[0] == "\n" + claims.table(root / fields["out"], fields["preset"])
