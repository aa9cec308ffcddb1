"""Question-answer samples: answers are right for their frames, kinds are balanced, hand-made facts."""

import jax
import numpy as np
import pytest
from recorded import CFG

from trackvla_jax.sim import humans as hu
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, VOCAB, WordTokenizer
from trackvla_jax.train import qa

TOK = WordTokenizer()


def _recount(ds, e, t):
    """Independent facts of a frame: visible slots, the front person, from the recorded pixels."""
    a = ds.arrays
    thr = CFG.label_pixel_frac * ds.image_size**2
    px, col = a["human_pixels"][e, t, 0], a["human_col"][e, t, 0]
    vis = [h for h in range(px.size) if px[h] >= thr and a["active"][e, h]]
    front = min(vis, key=lambda h: abs(col[h] - (ds.image_size - 1) / 2)) if vis else None
    return vis, front, col


def test_qa_batch_answers_are_right(generated):
    _, _, ds = generated
    a = ds.arrays
    n = 300
    b = ds.qa_batch(np.random.default_rng(5), batch=n)
    assert b["frames"].shape == (n, 1, 32, 32, 3) and b["view_mask"].all()
    assert b["tokens"].shape == (n, 28) and b["tokens"].dtype == np.int32
    assert b["answer_mask"].shape == (n, 28) and b["answer_mask"].dtype == bool
    assert b["tokens"].min() >= 0 and b["tokens"].max() < len(VOCAB)
    assert not (b["tokens"] == 1).any()  # no <unk>
    assert set(b["kind"].tolist()) == set(range(len(qa.QA_KINDS)))
    for i in range(n):
        e, t = b["episode"][i], b["t"][i]
        np.testing.assert_array_equal(b["frames"][i], a["obs"][e, t])
        toks, mask = b["tokens"][i], b["answer_mask"][i]
        used = np.nonzero(toks != PAD_ID)[0]
        assert np.array_equal(used, np.arange(used.size))  # question, answer, then only padding
        ans_pos = np.nonzero(mask)[0]
        assert ans_pos.size == 2 and ans_pos[-1] == used[-1] and np.all(np.diff(ans_pos) == 1)
        question = [VOCAB[x] for x in toks[: ans_pos[0]]]
        answer = [VOCAB[x] for x in toks[ans_pos]]
        assert answer[-1] == "." and question[-1] == "?"
        vis, front, col = _recount(ds, e, t)
        kind = qa.QA_KINDS[b["kind"][i]]
        if kind == "count":
            assert question == TOK.words("how many people are there ?")
            assert (
                answer[0]
                == ["zero", "one", "two", "three", "four", "five", "six", "seven", "eight"][len(vis)]
            )
        elif kind == "attribute":
            garment = question[2]
            value = int(a[garment][e, front])
            assert answer[0] == ("no" if value < 0 else COLOR_NAMES[value])
        elif kind == "yes_no":
            garment = "shirt" if question[-2] == "shirt" else "pants"
            said = question[-3]  # "... wear a <c> shirt ?" or "... wear <c> pants ?"
            truth = COLOR_NAMES[int(a[garment][e, front])]
            assert answer[0] == ("yes" if said == truth else "no")
        else:
            assert len(vis) == 2
            desc = question[6:-1]
            owners = [
                h for h in vis
                if desc == qa.describe(a["shirt"][e, h], a["pants"][e, h], a["hat"][e, h], a["tall"][e, h])
            ]  # fmt: skip
            assert len(owners) == 1
            other = next(h for h in vis if h != owners[0])
            assert answer[0] == ("left" if col[owners[0]] < col[other] else "right")


def test_qa_kinds_are_balanced_and_yes_no_too(generated):
    _, _, ds = generated
    b = ds.qa_batch(np.random.default_rng(6), batch=2000)
    kinds = np.bincount(b["kind"], minlength=4) / 2000
    # count is always valid; attribute and yes_no whenever anybody is visible (every frame here)
    assert kinds[0] == pytest.approx(kinds[3], abs=0.05) and kinds[1] > 0.2
    yn = b["kind"] == qa.QA_KINDS.index("yes_no")
    first = b["tokens"][yn][np.arange(yn.sum()), b["answer_mask"][yn].argmax(-1)]
    assert np.mean(first == TOK.id("yes")) == pytest.approx(0.5, abs=0.08)


_SAMPLE = jax.jit(qa.qa_sample, static_argnames="width")  # one compile per facts shape, not one per call


def _said(kind, facts, seed=0):
    """(question words, answer words) of `qa.qa_sample` of ``kind`` on hand-made ``facts``."""
    args = [np.asarray(facts[k]) for k in ("visible", "col", "shirt", "pants", "hat", "tall")]
    ids, said, answer = _SAMPLE(jax.random.PRNGKey(seed), kind, *args, width=facts["width"])
    words = [(VOCAB[int(i)], bool(a)) for i, s, a in zip(ids, said, answer) if s]
    return [w for w, a in words if not a], [w for w, a in words if a]


def test_qa_generators_on_hand_made_facts():
    facts = {
        "visible": np.array([True, True, False]),
        "col": np.array([20.0, 5.0, -1.0]),
        "width": 32,
        "shirt": np.array([0, 1, 2]),
        "pants": np.array([5, 5, 5]),
        "hat": np.array([-1, 3, -1]),
        "tall": np.array([True, False, True]),
    }
    described = set()
    for seed in range(16):  # either of the two is described, the target (slot 0, right of slot 1) or not
        q, a = _said(qa.QA_KINDS.index("match"), facts, seed)
        if a == ["right", "."]:
            assert " ".join(q) == (
                "which one matches the description of the tall person in the red shirt and black pants "
                "without a hat ?"
            )
            assert q == qa.match_question(0, 5, -1, True)  # the question recognition asks is this one
        else:
            assert a == ["left", "."] and q == qa.match_question(1, 5, 3, False)
        described.add(a[0])
    assert described == {"left", "right"}
    assert _said(qa.QA_KINDS.index("count"), facts) == (
        TOK.words("how many people are there ?"),
        ["two", "."],
    )
    code = qa.appearance_code(facts["shirt"], facts["pants"], facts["hat"], facts["tall"])
    valid = qa.qa_validity(facts["visible"][None], facts["col"][None], code[None], 32)
    np.testing.assert_array_equal(valid, [[True, True, True, True]])
    # too close together, or nobody visible
    valid = qa.qa_validity(
        np.array([[True, True, False], [False] * 3]),
        np.array([[10.0, 11.0, -1], [-1] * 3]),
        np.stack([code, code]),
        32,
    )
    np.testing.assert_array_equal(valid, [[True, True, False, True], [False, True, False, False]])
    garments = set()
    for seed in range(20):  # the front person (nearest the centre, column 20 vs 5) is slot 0
        q, a = _said(qa.QA_KINDS.index("attribute"), facts, seed)
        garments.add(q[2])
        assert a[0] == {"shirt": "red", "pants": "black", "hat": "no"}[q[2]]
    assert garments == {"shirt", "pants", "hat"}
    palette, answers = set(hu.PANTS_COLORS.tolist()), set()
    for seed in range(40):
        q, a = _said(qa.QA_KINDS.index("yes_no"), facts, seed)
        answers.add(a[0])
        truth = {"shirt": "red", "pants": "black"}[q[-2]]
        assert a[0] == ("yes" if q[-3] == truth else "no")
        assert q[:-3] == TOK.words("does the person in front of you wear") + (
            ["a"] if q[-2] == "shirt" else []
        )
        if q[-2] == "pants":
            assert COLOR_NAMES.index(q[-3]) in palette
    assert answers == {"yes", "no"}
    other = {**facts, "visible": np.array([False, True, True]), "col": np.array([-1.0, 5.0, 25.0])}
    sides = {tuple(_said(qa.QA_KINDS.index("match"), other, seed)[1]) for seed in range(16)}
    assert sides == {("left", "."), ("right", ".")}  # without the target, either one is described


def test_the_longest_question_has_max_question_words():
    visible, col = np.array([[True, True]]), np.array([[10.0, 50.0]])
    shirt, pants, hat, tall = (
        np.array([[0, 1]]),
        np.array([[5, 1]]),
        np.array([[2, 2]]),
        np.array([[True, False]]),
    )
    for seed in range(8):  # match is valid here; draw until it is the kind drawn
        tokens, answer, kind = qa.qa_tokens(
            jax.random.PRNGKey(seed), visible, col, shirt, pants, hat, tall, width=64, length=40
        )
        if int(kind[0]) == qa.QA_KINDS.index("match"):
            break
    assert int(kind[0]) == qa.QA_KINDS.index("match")
    assert int(np.argmax(answer[0])) == qa.MAX_QUESTION_WORDS  # a match question describing a hat
    assert int((tokens[0] != PAD_ID).sum()) == qa.MAX_QUESTION_WORDS + qa.MAX_ANSWER_WORDS
    with pytest.raises(ValueError, match="length: expected >= 23"):
        qa.qa_tokens(jax.random.PRNGKey(0), visible, col, shirt, pants, hat, tall, width=64, length=22)
