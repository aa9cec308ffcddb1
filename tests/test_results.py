"""The tables in results/ are generated: rebuilding them from the committed JSON gives the same text."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"


@pytest.mark.parametrize(
    ("script", "mode", "table", "patterns"),
    [
        (
            "bench_backbones.py",
            "--summary-only",
            "backbones.md",
            ("backbones_*.json", "qwen2_profile_*.json"),
        ),
        ("bench_sim.py", "--summary-only", "sim.md", ("sim_*.json",)),
        ("bench_serve.py", "--summary-only", "serve.md", ("serve_*.json",)),
        ("main_table.py", "report", "main_table.md", ("main_table_*.json",)),
        ("zero_shot.py", "report", "zero_shot.md", ("zero_shot_*.json",)),
        ("recognition.py", "report", "recognition.md", ("recognition_*.json",)),
        ("memory_need.py", "report", "memory_need.md", ("memory_need_*.json",)),
        ("ablation.py", "report", "ablation.md", ("ablation_*.json",)),
        ("qa_probe.py", "report", "qa_probe.md", ("qa_probe_*.json",)),
    ],
)
def test_summary_tables_rebuild_from_their_json(tmp_path, script, mode, table, patterns):
    for pattern in patterns:
        for f in RESULTS.glob(pattern):
            shutil.copy(f, tmp_path / f.name)
    subprocess.run(
        [sys.executable, str(ROOT / "experiments" / script), mode, "--out", str(tmp_path)],
        check=True,
        capture_output=True,
        cwd=ROOT,
    )
    assert (tmp_path / table).read_text() == (RESULTS / table).read_text()


def test_experiment_logs_show_after_orbax_took_the_root_logger():
    """Importing orbax gives the root logger absl's WARNING handler; the scripts' progress lines must
    still show (a run's log held none of its round lines before `common.setup_logging` forced it)."""
    code = (
        "import logging, sys; sys.path.insert(0, 'experiments'); import orbax.checkpoint, common; "
        "common.setup_logging(); logging.getLogger('trackvla_jax.train.dagger').info('round 1/7 collected')"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert "trackvla_jax.train.dagger: round 1/7 collected" in r.stderr, r.stderr


def test_a_splits_bank_follows_the_split_not_the_order_asked_and_dev_banks_are_apart():
    sys.path.insert(0, str(ROOT / "experiments"))
    import common

    keys = {(s, b): tuple(np.asarray(common.split_key(s, b))) for s in common.SPLITS for b in ("eval", "dev")}
    assert len(set(keys.values())) == 6  # every split and bank its own episodes
    assert keys["DT", "eval"] == tuple(np.asarray(jax.random.PRNGKey(common.EVAL_KEY + 1)))  # run 3's DT bank
    for bad in (("dt", "eval"), ("DT", "test")):
        with pytest.raises(ValueError, match="split_key"):
            common.split_key(*bad)


def test_a_partial_eval_keeps_the_file_only_when_it_holds_the_same_bank(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import common

    flags = ["--splits", "--baselines"]
    path = tmp_path / "main_table_cpu.json"
    ns = lambda splits=("STT",), baselines=None, **kw: argparse.Namespace(
        splits=splits, baselines=baselines, **{"episodes": 8, "worlds": 1024, "image_size": 64, **kw}
    )
    assert common.partial_table(path, ns(), flags) == {}  # no file yet
    old = {"episodes": 8, "worlds": 8, "image_size": 64, "rows": {"1/DT/expert": {"success": [1.0]}}}
    common.write_json(path, old)
    assert common.partial_table(path, ns(), flags) == old  # --worlds 1024 deals 8 episodes to 8 worlds
    assert common.partial_table(path, ns(worlds=8), flags) == old
    assert common.partial_table(path, ns(splits=None), flags) == {}  # a whole table starts afresh
    assert common.partial_table(path, ns(splits=None, baselines=[]), flags) == old  # `--baselines` alone
    with pytest.raises(SystemExit, match=r"holds episodes 8, worlds 8, .* not episodes 16, worlds 16"):
        common.partial_table(path, ns(episodes=16), flags)
    with pytest.raises(SystemExit, match=r"holds episodes 8, worlds 8, .* not episodes 8, worlds 4"):
        common.partial_table(path, ns(worlds=4), flags)  # 2 episodes a world: other policy keys
    common.write_json(path, {k: v for k, v in old.items() if k != "worlds"})
    with pytest.raises(SystemExit, match=r"--baselines: .* holds episodes 8, worlds unrecorded"):
        common.partial_table(path, ns(splits=None, baselines=[]), flags)  # a file from before the field


def test_the_main_table_pairs_four_views_with_one_only_where_both_were_played(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import main_table

    won = lambda *s: {"success": [float(x) for x in s]}
    rows = {"1/DT/expert": won(1, 1, 0, 1), "4/DT/expert": won(1, 1, 0, 1), "1/DT/full": won(0, 0, 0, 0, 1),
            "4/DT/full": won(1, 1, 1, 1, 1), "1/STT/full": won(1, 0), "4/AT/full": won(1, 0)}  # fmt: skip
    lines = main_table.views_lines(rows)
    assert lines[3] == "- DT expert: succeeds on the same episodes with 1 and 4 views"
    assert lines[4].startswith("- DT full: 4 views - 1 view +80.0 [")
    assert lines[4].endswith("(4 views better)")
    assert len(lines) == 5  # STT and AT have one of the two: no line
    rows["4/DT/expert"] = won(1, 0, 1, 1)
    assert "**2 episodes differ**" in main_table.views_lines(rows)[3]
    assert main_table.views_lines({"1/DT/full": won(1)}) == []
    worse = main_table.views_lines({"1/DT/full": won(*[1] * 40), "4/DT/full": won(*[0] * 40)})
    assert worse[3].endswith("(4 views worse)") and main_table.WHY_WORSE in worse[4]  # the reason cited
    assert "worse than one on DT (full);" in worse[4]


def test_the_qa_probe_reference_is_each_kinds_most_frequent_answer(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import qa_probe

    tokens = np.array([[5, 7, 1], [5, 7, 1], [5, 8, 1], [6, 9, 2], [6, 9, 3]])
    mask = np.array([[0, 1, 1]] * 3 + [[0, 0, 1]] * 2, bool)  # answers: "7 1" x2, "8 1"; "2", "3"
    kinds = np.array([0, 0, 0, 2, 2])
    share = qa_probe.majority_share({"tokens": tokens, "answer_mask": mask, "kind": kinds})
    assert share == {"attribute": 2 / 3, "match": 0.5}  # kinds never asked have no entry
    from trackvla_jax.tokenizer import WordTokenizer

    left, right = WordTokenizer().id("left"), WordTokenizer().id("right")
    qa = {"tokens": np.array([[5, left, 1], [5, right, 1], [5, left, 1], [5, 9, 1]]),
          "answer_mask": np.array([[0, 1, 1]] * 4, bool), "kind": np.array([2, 2, 2, 0])}  # fmt: skip
    visible = np.array([[1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 0, 0]], bool)
    col = np.array([[30.0, 50.0, 33.0], [60.0, 1.0, 10.0], [-1.0, 20.0, 40.0], [32.0, -1.0, -1.0]])
    # described: the left one at 30 (central); the right one at 60 (off); the left one at 20 (off)
    assert qa_probe.described_central(qa, visible, col, 64).tolist() == [True, False, False, False]


def test_an_ablation_eval_keeps_rows_only_from_a_table_of_the_same_recipe_and_bank(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import ablation

    path = tmp_path / "ablation_cpu.json"
    out = {"config": "scratch64", "set": ["data.split=DT"], "card": "cpu", "episodes": 8, "worlds": 8}
    assert ablation.kept_table(path, out, ["DT"], keep=True) == {}  # no file yet: every row is played
    old = {**out, "rows": {"DT/full": {"success": [1.0]}, "STT/full": {"success": [0.0]}}}
    ablation.common.write_json(path, old)
    assert ablation.kept_table(path, out, ["DT"], keep=True) == old
    with pytest.raises(SystemExit, match="holds STT rows this eval would lose; add --keep"):
        ablation.kept_table(path, out, ["DT"], keep=False)  # a DT-only eval would drop the STT row
    assert ablation.kept_table(path, out, list(ablation.SPLITS), keep=False) == {}  # afresh
    for field, other in (("set", []), ("episodes", 16), ("worlds", 4), ("config", "tiny")):
        with pytest.raises(SystemExit, match=f"--keep: .* holds .*{field} "):
            ablation.kept_table(path, {**out, field: other}, ["DT"], keep=True)
    ablation.common.write_json(path, {k: v for k, v in old.items() if k != "worlds"})
    with pytest.raises(SystemExit, match="worlds unrecorded"):
        ablation.kept_table(path, out, ["DT"], keep=True)  # a file from before the field
    keys = ["DT/expert", "STT/full", "DT/tim16", "AT/color_servo", "DT/full", "DT/no_tim"]
    assert list(ablation._ordered(dict.fromkeys(keys))) == [
        "STT/full", "DT/full", "DT/no_tim", "DT/tim16", "DT/expert", "AT/color_servo",
    ]  # fmt: skip
    ones, zeros = {"success": [1.0] * 40}, {"success": [0.0] * 40}
    assert ablation.ordering_lines({"DT/full": ones}) == []  # one row: no ordering to state
    lines = ablation.ordering_lines({"DT/full": zeros, "DT/no_tim": ones, "DT/no_cot_no_tim": ones})
    assert lines[-2] == "- full - no_tim: -100.0 [-100.0, -100.0] points: reversed"
    assert lines[-1] == "- no_tim - no_cot_no_tim: +0.0 [+0.0, +0.0] points: not resolved by the interval"
    assert ablation.ordering_lines({"DT/full": ones, "DT/no_cot_no_tim": zeros})[-1].endswith("holds")
    with_own = {"DT/full": zeros, "DT/no_tim": zeros, "DT/full_own": ones}
    assert ablation.ordering_lines(with_own)[-1].startswith("- full_own - no_tim: +")
    assert ablation.ordering_lines(with_own)[-1].endswith("holds")
    views = ablation.ordering_lines({"DT/full_own": ones, "DT/full_own_4v": zeros})  # said without ORDER
    assert views[1].startswith("The paper's 4 views > 1 view") and views[-1].endswith("points: reversed")
    assert views[-1].startswith("- full_own_4v - full_own: -100.0")
    args = types.SimpleNamespace(config="tiny", set=["model.image_size=32"])
    size = ablation.row_config("full", "tiny", args.set).model.image_size
    assert ablation.rigs(["no_tim", "full_own_4v", "full_own"], args) == {
        (1, size): ["no_tim", "full_own"], (4, size): ["full_own_4v"],
    }  # fmt: skip
    assert ablation.rigs([], args) == {(1, size): []}  # the reference rows' rig, even with no row to play
    both = {"success": [1.0] * 20 + [0.0] * 20, "tracking_rate": [0.5] * 40}
    rows = {**{k: {**v, "tracking_rate": [0.5] * 40} for k, v in with_own.items()}, "DT/tim16_own": both}
    assert ablation.difference_table(rows, "tim16", ["no_tim"]) == []  # no such reference row
    assert ablation.difference_table(rows, "full_own", ["tim16"]) == []  # none of the rows played
    table = ablation.difference_table(rows, "full_own", list(ablation.OWN_PAIRS))
    assert table[1] == "Paired differences on DT, full_own minus each row (95% intervals, percentage points):"
    assert [line.split(" | ")[0] for line in table[5:]] == ["| full_own - no_tim", "| full_own - tim16_own"]
    assert table[-1].startswith("| full_own - tim16_own | +50.0 [")
    assert table[-1].endswith("| +0.0 [+0.0, +0.0] |")
    rec = {k: [1.0, 0.0] * 20 for k in ablation.RECORDS}
    seed1 = {
        "card": "cpu",
        "config": "scratch64",
        "episodes": 40,
        "set": ["train.seed=1"],
        "tag": "seed1",
        "rows": {"DT/full_own": rec, "DT/no_tim": rec},
        "trained_on": {"full_own": "H200", "no_tim": "H100"},
    }
    ablation.common.write_json(tmp_path / "seed" / "ablation_seed1_cpu.json", seed1)  # a file without full
    text = ablation.report(types.SimpleNamespace(out=tmp_path / "seed"))
    assert "## cpu (`seed1`), config `scratch64`, 40 episodes per cell" in text
    assert "| full_own - no_tim | +0.0 [+0.0, +0.0] |" in text
    assert "Not trained and evaluated yet: full, no_cot_no_tim, " in text
    assert "as its export records it): full_own on H200, no_tim on H100." in text
    other = {**seed1, "card": "gpu", "tag": None, "rows": {"DT/full_own": {**rec, "success": [0.0] * 40}}}
    ablation.common.write_json(tmp_path / "seed" / "ablation_gpu.json", other)
    ablation.common.write_json(tmp_path / "seed" / "ablation_cpu.json", {**seed1, "tag": None})
    text = ablation.report(types.SimpleNamespace(out=tmp_path / "seed"))
    assert "- DT/full_own: 50.0% on cpu, 0.0% on gpu; 20 of 40 episodes end otherwise" in text
    assert "DT/no_tim: " not in text  # one card's row only; the tagged file is another training run
    assert text.index("## cpu, config") < text.index("## cpu (`seed1`)")  # a tagged file after the cards'
    assert text.count("as the untagged table's: DT/full_own, DT/no_tim.") == 1  # seed1 against cpu, not gpu


def test_a_policy_told_another_persons_description_acts_on_that_sentence(monkeypatch):
    """perception_gap's description test: the wrapped policy sees human 1's description, not the target's,
    and the paired difference is taken over the same episodes."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import jax
    import jax.numpy as jnp
    import perception_gap as pg

    from trackvla_jax.sim.env import EnvConfig, make_env
    from trackvla_jax.sim.instructions import instruction_ids, instruction_text
    from trackvla_jax.sim.policies import Policy

    env = make_env(EnvConfig(split="STT", num_views=1, image_size=32))  # the config of test_rollout's resets
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    seen = Policy("seen", init=lambda s: s.instruction, act=lambda c, s, k: (s.instruction, jnp.zeros(3)))
    told = pg.told_of_another(seen)
    assert told.name == "seen told human 1's description" and told.privileged and told.bind is None
    got, _ = told.act(told.init(state), state, jax.random.PRNGKey(0))
    want = instruction_ids(state.sim.humans.appearance, 1)
    assert instruction_text(got) == instruction_text(want) != instruction_text(state.instruction)  # distinct
    rows = {"policy": {"success": [1, 1, 0, 0]}, "other": {"success": [0, 1, 0, 0]}}
    d = pg.paired_to_policy(rows)["other"]
    assert d["n"] == 4 and d["mean"] == -0.25 and d["lo"] < -0.25 < d["hi"]
    assert pg.paired_to_policy({"other": rows["other"]}) == {}


def test_a_policy_with_its_tim_fed_reads_only_the_replaced_token_and_confidence(monkeypatch):
    """perception_gap's TIM rows: after each step the next TIM update reads confidence 0 ("empty": the memory
    never adopts a candidate) or the state's label with confidence 1 / 0 for <invalid> ("true")."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import jax.numpy as jnp
    import perception_gap as pg

    from trackvla_jax import policy as policy_lib
    from trackvla_jax.configs import get_config
    from trackvla_jax.sim.policies import Policy

    cfg = get_config("tiny").model
    inv = cfg.polar.invalid_id

    def act(carry, state, key):  # the model's step: a token and a confidence of its own
        return carry.replace(
            prev_token=jnp.int32(7), prev_confidence=jnp.float32(0.9), t=carry.t + 1
        ), jnp.zeros(3)

    own = Policy("policy", init=lambda s: policy_lib.init_carry(cfg), act=act)
    with pytest.raises(ValueError, match="how: expected 'empty' or 'true'"):
        pg.tim_fed(own, cfg.polar, "half")
    for label in (3, inv):
        state = types.SimpleNamespace(info={"label": jnp.int32(label)})
        carry, _ = pg.tim_fed(own, cfg.polar, "true").act(own.init(state), state, None)
        assert int(carry.prev_token) == label and float(carry.prev_confidence) == float(label != inv)
        empty = pg.tim_fed(own, cfg.polar, "empty")
        assert empty.privileged and empty.bind is None
        carry, _ = empty.act(own.init(state), state, None)
        assert int(carry.prev_token) == 7 and float(carry.prev_confidence) == 0.0
        carry = carry.replace(prev_fine=jnp.ones_like(carry.prev_fine))
        assert not bool(policy_lib._tim_step(cfg, carry).initialized)  # confidence 0: the memory stays null
        carry = carry.replace(prev_confidence=jnp.float32(0.9))
        assert bool(policy_lib._tim_step(cfg, carry).initialized)  # the model's own would have been adopted


def test_token_errors_by_view_split_the_labelled_steps_by_the_front_camera(monkeypatch):
    """perception_gap's per-view split: only labelled steps count, each on its side of the front-view
    test, and the angle miss is taken where the model named a sector."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import perception_gap as pg

    front = np.array([1, 1, 0, 0, 0, 1], bool)
    labelled = np.array([1, 1, 1, 1, 1, 0], bool)
    said = np.array([1, 0, 1, 1, 0, 1], bool)
    exact = np.array([1, 0, 0, 1, 0, 1], bool)
    ang = np.array([0.0, 90.0, 30.0, 3.0, 0.0, 0.0])
    got = pg._by_view(front, labelled, said, exact, ang)
    want_front = {"steps": 2, "said_invalid": 0.5, "exact_sector": 0.5, "angle_over_24deg": 0.0}
    assert got["front view"] == want_front
    assert got["other views only"] == pytest.approx(
        {"steps": 3, "said_invalid": 1 / 3, "exact_sector": 1 / 3, "angle_over_24deg": 0.5}
    )


def test_own_token_corrected_replaces_only_its_part_where_both_name_a_sector(monkeypatch):
    """perception_gap's split of the token error: "distance" keeps the own bearing and takes the label's
    distance, "angle" the reverse, "sector" the label's whole sector, and wherever the own token or the
    label is <invalid> the own token stands; "validity" takes the label only where one of the two is
    <invalid> and the other not."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import jax.numpy as jnp
    import perception_gap as pg

    from trackvla_jax import polar_cot
    from trackvla_jax.configs import get_config

    cfg = get_config("tiny").model
    polar, inv = cfg.polar, cfg.polar.invalid_id
    with pytest.raises(ValueError, match="part: expected one of"):
        pg.own_token_corrected(cfg, "both")
    label = polar_cot.encode(polar, 0.5, 1.6)
    own = polar_cot.encode(polar, -1.0, 3.9)
    la, ld, _ = polar_cot.decode(polar, label)
    oa, od, _ = polar_cot.decode(polar, own)
    state = types.SimpleNamespace(info={"label": label})
    want = {"distance": polar_cot.encode(polar, oa, ld), "angle": polar_cot.encode(polar, la, od),
            "sector": label}  # fmt: skip
    for part, token in want.items():
        fix = pg.own_token_corrected(cfg, part)
        assert int(fix(state, None)(own)) == int(token) not in (int(own), inv)
        assert int(fix(state, None)(jnp.int32(inv))) == inv  # said <invalid>: kept
        unseen = types.SimpleNamespace(info={"label": jnp.int32(inv)})
        assert int(fix(unseen, None)(own)) == int(own)  # the label is <invalid>: the own token kept
    fix = pg.own_token_corrected(cfg, "validity")
    assert int(fix(state, None)(own)) == int(own)  # both name a sector: the own one stands
    assert int(fix(state, None)(jnp.int32(inv))) == int(label)  # said <invalid> in view: the label
    assert int(fix(unseen, None)(own)) == inv  # named a sector for an unseen target: <invalid>
    assert int(fix(unseen, None)(jnp.int32(inv))) == inv
    fix = pg.own_token_corrected(cfg, "missed")
    assert int(fix(state, None)(jnp.int32(inv))) == int(label)  # said <invalid> in view: the label
    assert int(fix(state, None)(own)) == int(own)
    assert int(fix(unseen, None)(own)) == int(own)  # a sector for an unseen target stays


def test_a_wrong_bearing_counts_as_another_person_only_near_one_the_cameras_show(monkeypatch):
    """perception_gap's look at the large bearing misses: a miss counts where the own bearing lies within
    12 degrees of another person who is seen, not of one who is not, and only the wrong steps count."""
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import perception_gap as pg

    own = np.deg2rad(np.array([100.0, -170.0, 40.0, 0.0]))
    others = np.deg2rad(np.array([[95.0, 0.0], [175.0, 0.0], [45.0, 0.0], [0.0, 0.0]]))  # 2 other slots
    seen = np.array([[1, 0], [1, 0], [0, 1], [1, 1]], bool)  # step 2: the one at 45 deg is not seen
    wrong = np.array([1, 1, 1, 0], bool)  # step 3 at a seen person, but its bearing was right
    # the seen others mirrored about the target: step 0 at 25 deg, step 1 at -170 (2 x 2.5 - 175), step 2 80
    label = np.deg2rad(np.array([60.0, 2.5, 40.0, 0.0]))
    got = pg._at_another_person(own, label, others, seen, wrong)
    assert got == {"steps": 3, "share": pytest.approx(1 / 3), "another_seen": 1.0,
                   "share_mirrored": pytest.approx(1 / 3), "within_deg": 12.0}  # fmt: skip
    assert pg._at_another_person(own, label, others, seen, np.zeros(4, bool))["share"] is None
