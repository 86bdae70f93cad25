"""Every bad input is one line on stderr, exit code 2, before jax or MuJoCo are imported, and
nothing on disk changes; `list` and `--help` say what there is."""
import hashlib
import os
import pathlib
import re
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Runs the CLI and exits 99 if it imported jax or MuJoCo (validation must not need them).
PROBE = ("import sys; from gmbcd_jax.cli import main; rc = main(sys.argv[1:]); "
         "sys.exit(99 if {'jax', 'mujoco'} & set(sys.modules) else rc)")
OK = "{duration: 500}"
CTX = f"contexts: [{OK}, {{duration: 500, target_velocity: 3.0}}]\n"

# (id, study file text (None: no file), arguments after `experiment`, fragments of the one line)
CASES = [
    ("name_escapes", 'name: "../../escaped"\n' + CTX, ["bad.yaml"], ["name='../../escaped'", "folder name"]),
    ("name_empty", 'name: ""\n' + CTX, ["bad.yaml"], ["name=''", "folder name"]),
    ("name_number", "name: 123\n" + CTX, ["bad.yaml"], ["name=123", "folder name"]),
    ("steps_not_sum", CTX + "steps: 2000\n", ["bad.yaml"], ["steps=2000", "sum of the contexts' durations (1000)"]),
    ("steps_past_scenario", "scenario: drift_leg\nscenario_steps: 1000\nsteps: 2000\n", ["bad.yaml"],
     ["steps=2000", "scenario_steps (1000)"]),
    ("seeds_fraction", CTX + "seeds: 1.9\n", ["bad.yaml"], ["seeds=1.9", "integer"]),
    ("seeds_zero", CTX + "seeds: 0\n", ["bad.yaml"], ["seeds=0", "[1, 1024]"]),
    ("seeds_string", CTX + "seeds: five\n", ["bad.yaml"], ["seeds='five'", "integer"]),
    ("seeds_1e3", CTX + "seeds: 1e3\n", ["bad.yaml"], ["seeds=1000.0", "[1, 1024]"]),
    ("seeds_range_empty", CTX + "seeds: 4:4\n", ["bad.yaml"], ["seeds='4:4'", "range A:B", "A < B"]),
    ("duplicate_key", CTX + "seeds: 1\nseeds: 2\n", ["bad.yaml"], ["NAME='bad.yaml'", "line 3: duplicate key 'seeds'"]),
    ("scenario_and_contexts", "scenario: drift_leg\n" + CTX, ["bad.yaml"], ["scenario='drift_leg'", "not both"]),
    ("no_scenario", "seeds: 2\n", ["bad.yaml"], ["scenario=None", "is required"]),
    ("scenario_unknown", "scenario: drift_legs\n", ["bad.yaml"], ["scenario='drift_legs'", "did you mean 'drift_leg'"]),
    ("scenario_steps_negative", "scenario: drift_leg\nscenario_steps: -5\n", ["bad.yaml"], ["scenario_steps=-5"]),
    ("override_total_steps", CTX + "overrides: {quick: {total_steps: 5}}\n", ["bad.yaml"],
     ["overrides.quick.total_steps=5", "set by the study"]),
    ("overrides_number", CTX + "overrides: 5\n", ["bad.yaml"], ["overrides=5", "mapping"]),
    ("overrides_preset", CTX + "overrides: {quik: {}}\n", ["bad.yaml"], ["overrides.quik", "did you mean 'quick'"]),
    ("duration_1e20", "contexts: [{duration: 1e20}]\n", ["bad.yaml"], ["contexts[0].duration=1e+20", "integer"]),
    ("duration_int32", "contexts: [{duration: 3000000000}]\n", ["bad.yaml"],
     ["contexts[0].duration=3000000000", "2147483647"]),
    ("duration_sum_int32", "contexts: [{duration: 2000000000}, {duration: 2000000000}]\n", ["bad.yaml"],
     ["sum of durations=4000000000", "2147483647"]),
    ("drift_first", "contexts: [{type: drift, duration: 5}]\n", ["bad.yaml"], ["contexts[0].type='drift'"]),
    ("leg_factor_range", "contexts: [{duration: 5, leg_factor: 2}]\n", ["bad.yaml"], ["leg_factor=2", "[0.0, 1.0]"]),
    ("velocity_string", "contexts: [{duration: 5, target_velocity: fast}]\n", ["bad.yaml"], ["target_velocity='fast'"]),
    ("algorithms_empty", CTX + "algorithms: []\n", ["bad.yaml"], ["algorithms=[]", "non-empty list"]),
    ("algorithms_string", CTX + "algorithms: sac\n", ["bad.yaml"], ["algorithms='sac'", "non-empty list"]),
    ("algorithms_unknown", CTX + "algorithms: [sac, mbdc]\n", ["bad.yaml"], ["algorithms[1]='mbdc'", "did you mean 'mbcd'"]),
    ("record_list", CTX + "record: [1, 2]\n", ["bad.yaml"], ["record=[1, 2]", "mapping"]),
    ("record_no_start", CTX + "record: {length: 10}\n", ["bad.yaml"], ["record.start=None", "required"]),
    ("record_past_end", CTX + "record: {start: 900, length: 200}\n", ["bad.yaml"], ["record.length=200", "[1, 100]"]),
    ("unknown_key", CTX + "sedes: 2\n", ["bad.yaml"], ["sedes='<unknown key>'", "did you mean 'seeds'"]),
    ("suite_numbers", "studies: [1, 2]\n", ["bad.yaml"], ["studies=[1, 2]", "list of study names"]),
    ("suite_missing_study", "studies: [drift_leg, nope.yaml]\n", ["bad.yaml"], ["NAME='nope.yaml'", "no such file"]),
    ("not_a_mapping", "- 1\n- 2\n", ["bad.yaml"], ["bad.yaml=[1, 2]", "mapping"]),
    ("yaml_syntax", "name: [unclosed\n", ["bad.yaml"], ["NAME='bad.yaml'", "not valid YAML: line 2"]),
    ("not_utf8", b"name: \xff\xfe\n", ["bad.yaml"], ["NAME='bad.yaml'", "not UTF-8"]),
    ("directory", "<dir>", ["bad.yaml"], ["NAME='bad.yaml'", "Is a directory"]),
    ("missing_file", None, ["missing.yaml"], ["NAME='missing.yaml'", "no such file"]),
    ("unknown_study", None, ["drift_legs"], ["NAME='drift_legs'", "did you mean 'drift_leg'"]),
    ("steps_int32", None, ["drift_leg", "--steps", "3000000000"], ["--steps=3000000000", "2147483647"]),
    ("steps_zero", None, ["drift_leg", "--steps", "0"], ["--steps=0"]),
    ("steps_text", None, ["drift_leg", "--steps", "many"], ["--steps", "'many'"]),
    ("seeds_huge", None, ["drift_leg", "--seeds", "100000000"], ["--seeds=100000000", "[1, 1024]"]),
    ("seeds_flag_fraction", None, ["drift_leg", "--seeds", "1.9"], ["--seeds", "'1.9'"]),
    ("seeds_range_backwards", None, ["drift_leg", "--seeds", "5:3"], ["--seeds='5:3'", "range A:B"]),
    ("seeds_range_open", None, ["drift_leg", "--seeds", "3:"], ["--seeds='3:'", "range A:B"]),
    ("algos_empty", None, ["drift_leg", "--algos", ""], ["--algos=''"]),
    ("algos_trailing_comma", None, ["drift_leg", "--algos", "sac,"], ["--algos=''"]),
    ("algos_twice", None, ["drift_leg", "--algos", "sac,sac"], ["--algos='sac,sac'", "once"]),
    ("algos_unknown", None, ["drift_leg", "--algos", "game-mbcd"], ["--algos='game-mbcd'", "did you mean 'game_mbcd'"]),
    ("preset_unknown", None, ["drift_leg", "--preset", "quik"], ["--preset='quik'", "did you mean 'quick'"]),
    ("flag_unknown", None, ["drift_leg", "--sedes", "2"], ["unrecognized arguments: --sedes 2"]),
]


def tree_hash(root: pathlib.Path) -> str:
    """A hash of every path and file content under root."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.mark.parametrize("text,args,fragments", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_changes_nothing(tmp_path, text, args, fragments):
    if text == "<dir>":
        (tmp_path / "bad.yaml").mkdir()
    elif text is not None:
        path = tmp_path / "bad.yaml"
        path.write_bytes(text) if isinstance(text, bytes) else path.write_text(text)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("earlier results")
    before = tree_hash(tmp_path)
    res = subprocess.run([sys.executable, "-c", PROBE, "experiment", *args], cwd=tmp_path, env=_env(),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)  # 99: jax was imported
    assert res.stdout == "" and "Traceback" not in res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    for internal in ("SEEDS", "ALGOS", "FORCE=1", "OUT=", " total_steps="):
        assert internal not in lines[0]
    assert tree_hash(tmp_path) == before


def test_bad_input_fails_in_under_a_second(tmp_path):
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "gmbcd_jax", "experiment", "drift_leg", "--seeds", "0"],
                         cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=60)
    elapsed = time.perf_counter() - t0
    assert res.returncode == 2 and res.stderr.startswith("error: --seeds=0")
    assert elapsed < 1.0, elapsed
    assert list(tmp_path.iterdir()) == []  # no results/, no MUJOCO_LOG.TXT


def test_list_describes_studies_and_marks_suites(tmp_path):
    res = subprocess.run([sys.executable, "-c", PROBE, "list"], cwd=tmp_path, env=_env(),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr  # quiet, and no jax import
    lines = {ln.split()[0]: ln for ln in res.stdout.splitlines()}
    assert set(lines) >= {"stationary", "abrupt_leg", "drift_leg", "loglik_drift", "thesis"}
    assert "Thesis Figure 3" in lines["drift_leg"]
    assert "[suite: stationary, abrupt_leg" in lines["thesis"] and "[suite" not in lines["drift_leg"]
    assert list(tmp_path.iterdir()) == []


def test_help_documents_flags_presets_exit_codes_and_files():
    res = subprocess.run([sys.executable, "-m", "gmbcd_jax", "experiment", "--help"], env=_env(),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    for text in ("--seeds", "--algos", "--steps", "--preset", "--out", "--force", "--resume",
                 "--no-progress", "--verbose", "thesis", "quick", "tiny", "exit codes", "experiment.json",
                 "episodes.csv", "summary.md", "checkpoints/"):
        assert text in res.stdout, text
    assert "exit codes" in subprocess.run([sys.executable, "-m", "gmbcd_jax", "--help"], env=_env(),
                                          capture_output=True, text=True, timeout=60).stdout


def test_builtin_scenario_names_match_the_schedules():
    """validation.SCENARIOS (checked without jax) names exactly the scenarios schedules builds."""
    from gmbcd_jax.envs import schedules
    from gmbcd_jax.validation import ConfigError, SCENARIOS
    for name in SCENARIOS:
        assert schedules.builtin_contexts(name, 60000)
    with pytest.raises(ConfigError, match=re.escape(str(list(SCENARIOS)))):
        schedules.builtin_contexts("nope", 60000)


def test_seeds_are_a_count_or_a_range_in_flags_and_study_files(tmp_path):
    from gmbcd_jax.validation import check_run_args, load, seed_range
    assert seed_range("--seeds", "3") == (0, 1, 2) and seed_range("--seeds", "3:5") == (3, 4)
    check_run_args("3:5")
    (tmp_path / "s.yaml").write_text(CTX + "seeds: 3:5\n")  # not YAML 1.1's base-60 integer 185
    assert load(str(tmp_path / "s.yaml")).seeds == (3, 4)
