"""Campaign and sweep specs: every problem is one error naming the user's file and key (as
data and in the one-line message), raised before anything is written."""

import pickle
from pathlib import Path

import pytest

from cosim.studies.campaign import CampaignError, load_campaign_spec, run_campaign
from cosim.studies.sweep import SweepError, load_sweep_spec, run_sweep
from tests.helpers import sweep_hooks as hooks

SHIPPED = Path(__file__).resolve().parents[3] / "sumo_scenarios"
BASE = SHIPPED / "campaign_base.toml"
PAPER = SHIPPED / "paper_overtake_abort.toml"

GOOD_SAMPLE = '[sample]\n"lead.speed" = [4.0, 8.0]\n'


def _campaign(tmp_path: Path, top: str = "", tables: str = GOOD_SAMPLE,
              base: str | None = None) -> Path:
    path = tmp_path / "my_campaign.toml"
    base_line = f'base = "{BASE}"\n' if base is None else base
    path.write_text(f"{base_line}samples = 2\n{top}{tables}")
    return path


CAMPAIGN_CASES = [
    # (top-level lines, tables, expected key, needle)
    ('timeout_s = "ten minutes"\n', GOOD_SAMPLE, "timeout_s", "expected a number"),
    ("timeout_s = -5\n", GOOD_SAMPLE, "timeout_s", "> 0"),
    ("sample = 5\n", "", "sample", "expected a table"),
    ("samples_ = 3\n", GOOD_SAMPLE, "samples_", "did you mean 'samples'"),
    ("seed = -1\n", GOOD_SAMPLE, "seed", ">= 0"),
    ("seed = 1.5\n", GOOD_SAMPLE, "seed", "expected an integer"),
    ("", '[sample]\n"lead.speed" = [8.0, 4.0]\n', 'sample."lead.speed"', "low <= high"),
    ("", '[sample]\n"lead.speed" = [1.0, 2.0, 3.0]\n', 'sample."lead.speed"', "2 values"),
    ("", '[sample]\n"lead.speed" = "fast"\n', 'sample."lead.speed"', "[low, high]"),
    ("", '[sample]\n"lead.speed" = [4.0, 8.0]\n'
         '"ego.desired_speed" = { offset_from = "lead.speed", rnage = [1.0, 2.0] }\n',
     'sample."ego.desired_speed".rnage', "did you mean 'range'"),
    ("", '[sample]\n"lead.speed" = { offset_from = "lead.speed", range = [1.0, 2.0] }\n',
     'sample."lead.speed".offset_from', "itself"),
    ("", '[sample]\n"lead.speed" = [4.0, 8.0]\n'
         '"ego.desired_speed" = { offset_from = "lead.speed", range = [1.0, 2.0] }\n'
         '"oncoming.speed_mean_mps" = { offset_from = "ego.desired_speed", range = [0.0, 1.0] }\n',
     'sample."oncoming.speed_mean_mps".offset_from', "do not chain"),
    ("", '[sample]\n"ego.desired_speed" = { offset_from = "lead.speed", range = [1.0, 2.0] }\n',
     'sample."ego.desired_speed".offset_from', "not a sampled key"),
    ("", '[sample]\n"lead.sped" = [4.0, 8.0]\n', 'sample."lead.sped"', "did you mean"),
    ("", '[sample]\n"lead.speed" = [-3.0, 8.0]\n', 'sample."lead.speed"', "must be >= 0"),
    ("", GOOD_SAMPLE + '[variants]\n"a__b" = []\n', "variants.a__b", "without '__'"),
    ("", GOOD_SAMPLE + '[variants]\n"a.b" = ["x"]\n', 'variants."a.b"', "expected section.key"),
    ("", GOOD_SAMPLE + '[variants]\nx = "planner.abort=false"\n', "variants.x",
     "expected an array"),
    ("", GOOD_SAMPLE + '[variants]\nx = ["planner.abrot=false"]\n', "variants.x",
     "did you mean 'abort'"),
    # variant names become DIR/samples/<name>__NNNN.toml: nothing may land outside DIR
    ("", GOOD_SAMPLE + '[variants]\n"../../ESCAPED" = []\n', 'variants."../../ESCAPED"',
     "use only letters"),
    ("", GOOD_SAMPLE + '[variants]\n"/abs" = []\n', 'variants."/abs"', "use only letters"),
    # each key alone is fine, together the lead starts beyond the end of the road
    ("", '[sample]\n"ego.start_s_m" = [50.0, 2800.0]\n"lead.start_gap_m" = [10.0, 500.0]\n',
     "variants.planner", "outside the road"),
]


@pytest.mark.parametrize(("top", "tables", "key", "needle"), CAMPAIGN_CASES)
def test_a_bad_campaign_spec_names_the_users_file_and_key(tmp_path: Path, top: str,
                                                          tables: str, key: str,
                                                          needle: str) -> None:
    path = _campaign(tmp_path, top, tables)
    with pytest.raises(CampaignError) as err:
        load_campaign_spec(path)
    exc = err.value
    assert (exc.file, exc.key) == (str(path), key), str(exc)
    assert str(exc).startswith(f"{path}: {key}: ") and "\n" not in str(exc)
    assert needle in exc.message


@pytest.mark.parametrize(("base", "needle"), [
    ("base = 123\n", "expected a file path string"),
    ('base = "nope.toml"\n', "no such file"),
    ("", "missing required key"),
])
def test_a_bad_campaign_base_is_reported_under_base(tmp_path: Path, base: str,
                                                    needle: str) -> None:
    with pytest.raises(CampaignError) as err:
        load_campaign_spec(_campaign(tmp_path, base=base))
    assert err.value.key == "base" and needle in err.value.message


def test_a_campaign_with_a_bad_timeout_fails_before_writing_and_names_the_campaign_file(
        tmp_path: Path) -> None:
    path = _campaign(tmp_path, 'timeout_s = "ten minutes"\n')
    out = tmp_path / "out"
    with pytest.raises(CampaignError) as err:
        run_campaign(path, out, workers=1, progress=False)
    assert err.value.file == str(path) and "campaign_sweep" not in str(err.value)
    assert not out.exists()


def test_an_offset_range_is_checked_at_its_real_extremes(tmp_path: Path) -> None:
    # 0.1 + 0.5 is a valid rate; the offset key's own range alone would also be, but a fixed
    # stand-in for the offset (e.g. +1000) would not
    spec = load_campaign_spec(_campaign(tmp_path, tables=(
        '[sample]\n"faults.nmpc_failure_rate" = [0.0, 0.1]\n'
        '"faults.dropout_rate" = { offset_from = "faults.nmpc_failure_rate", '
        'range = [0.0, 0.5] }\n')))
    assert [r.offset_from for r in spec.ranges] == [None, "faults.nmpc_failure_rate"]
    with pytest.raises(CampaignError) as err:
        load_campaign_spec(_campaign(tmp_path, tables=(
            '[sample]\n"faults.nmpc_failure_rate" = [0.0, 0.6]\n'
            '"faults.dropout_rate" = { offset_from = "faults.nmpc_failure_rate", '
            'range = [0.0, 0.5] }\n')))
    assert err.value.key == 'sample."faults.dropout_rate"' and "[0, 1]" in err.value.message


SWEEP_CASES = [
    ('base = "{paper}"\nseeds = 2.5\n', "seeds", "expected an integer"),
    ('base = "{paper}"\nseeds = 2\ntimeout_s = "ten minutes"\n', "timeout_s",
     "expected a number"),
    ('base = 123\nseeds = 2\n', "base", "file path string"),
    ('base = "{paper}"\nseeds = 2\ngrid = 5\n', "grid", "expected a table"),
    ('base = "{paper}"\nseeds = 2\nsave_runs = "yes"\n', "save_runs", "true or false"),
    ('base = "{paper}"\nseeds = 2\nseed = 3\n', "seed", "expected base, seeds, grid"),
    ('base = ["{paper}", "{paper}"]\nseeds = 2\n', "base", "twice"),
    ('base = "{paper}"\nseeds = 2\n[grid]\n"lead.speed" = [5.0, 5.0]\n', 'grid."lead.speed"',
     "duplicate value"),
    ('base = "{paper}"\nseeds = 100001\n', "seeds", "must be in [1, 100000]"),
    ('base = "{paper}"\nseeds = 2\n[grid]\n"lead.speed" = [5.0, 56.0]\n', None,
     "lead.speed_mps: must be <= 55.56"),
]


@pytest.mark.parametrize(("body", "key", "needle"), SWEEP_CASES)
def test_a_bad_sweep_spec_names_its_file_and_key_before_writing(tmp_path: Path, body: str,
                                                                key: str | None,
                                                                needle: str) -> None:
    path = tmp_path / "my_sweep.toml"
    path.write_text(body.replace("{paper}", str(PAPER)))
    out = tmp_path / "out"
    with pytest.raises(SweepError) as err:
        run_sweep(path, out, workers=1, progress=False, run_fn=hooks.fake_run)
    exc = err.value
    assert (exc.file, exc.key) == (str(path), key), str(exc)
    assert str(exc).startswith(f"{path}: {key + ': ' if key else ''}") and needle in exc.message
    assert not out.exists()


def test_spec_errors_keep_file_and_key_through_pickling(tmp_path: Path) -> None:
    # sweep workers hand exceptions back pickled
    path = tmp_path / "my_sweep.toml"
    path.write_text(f'base = "{PAPER}"\nseeds = 0\n')
    with pytest.raises(SweepError) as err:
        load_sweep_spec(path)
    copy = pickle.loads(pickle.dumps(err.value))
    assert type(copy) is SweepError
    assert (copy.file, copy.key, str(copy)) == (str(path), "seeds", str(err.value))


def test_seeds_counted_from_a_scenarios_seed_stay_in_sumos_range(tmp_path: Path) -> None:
    base = tmp_path / "late.toml"
    base.write_text(f"[scenario]\nseed = {2**31 - 3}\n")
    path = tmp_path / "my_sweep.toml"
    path.write_text(f'base = "{base}"\nseeds = 3\nseed_from_scenario = true\n')
    load_sweep_spec(path)  # seeds 2^31 - 3 .. 2^31 - 1: fine
    path.write_text(f'base = "{base}"\nseeds = 4\nseed_from_scenario = true\n')
    with pytest.raises(SweepError) as err:
        load_sweep_spec(path)
    assert err.value.key == "seeds" and "2147483648" in err.value.message


def test_resuming_a_campaign_with_a_changed_spec_is_refused(tmp_path: Path) -> None:
    path = _campaign(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    # DIR as a started campaign leaves it: the spec's copy and the generated sweep spec
    (out / "campaign_spec.toml").write_text(path.read_text())
    (out / "campaign_sweep.toml").write_text("# stands in for the generated sweep spec\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    path.write_text(path.read_text().replace("[4.0, 8.0]", "[4.0, 9.0]"))
    with pytest.raises(CampaignError) as err:
        run_campaign(path, out, workers=1, progress=False, resume=True)
    assert err.value.file == str(path) and "differs from the spec" in err.value.message
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # the same spec, re-laid out with a comment, is the same spec: it gets past the check
    path.write_text("# a comment\n" + (out / "campaign_spec.toml").read_text())
    with pytest.raises(SweepError, match="missing required key"):
        run_campaign(path, out, workers=1, progress=False, resume=True)


def test_a_campaign_of_more_samples_than_files_it_may_write_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "huge.toml"
    path.write_text(f'base = "{BASE}"\nsamples = 100001\n{GOOD_SAMPLE}')
    with pytest.raises(CampaignError) as err:
        load_campaign_spec(path)
    assert err.value.key == "samples" and "[1, 100000]" in err.value.message
