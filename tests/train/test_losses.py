import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax import polar_cot
from trackvla_jax.polar_cot import PolarCoTConfig
from trackvla_jax.train import losses


def test_reasoning_loss_against_numpy_and_the_soft_target():
    cfg = PolarCoTConfig(num_angle_bins=8, num_dist_bins=4)
    logits = jax.random.normal(jax.random.PRNGKey(0), (6, cfg.vocab_size)) * 3.0
    label = jnp.asarray([0, 5, 31, cfg.invalid_id, 17, 9])
    x = np.asarray(logits, np.float64)
    logp = x - x.max(-1, keepdims=True)
    logp = logp - np.log(np.exp(logp).sum(-1, keepdims=True))
    want = -logp[np.arange(6), np.asarray(label)].mean()
    np.testing.assert_allclose(losses.reasoning_loss(logits, label), want, rtol=1e-5)
    one_hot = polar_cot.soft_label(cfg, label, 0.0, 0.0)
    np.testing.assert_allclose(losses.reasoning_loss(logits, label, one_hot), want, rtol=1e-5)
    soft = polar_cot.soft_label(cfg, label, 1.0, 1.0)
    np.testing.assert_allclose(
        losses.reasoning_loss(logits, label, soft), -(np.asarray(soft) * logp).sum(-1).mean(), rtol=1e-5
    )
    with pytest.raises(ValueError, match="target"):
        losses.reasoning_loss(logits, label, soft[:, :-1])


def test_soft_target_charges_a_near_miss_less_than_a_far_one():
    cfg = PolarCoTConfig()
    label = polar_cot.encode(cfg, jnp.asarray([0.0]), jnp.asarray([2.0]))
    near = polar_cot.encode(cfg, jnp.asarray([0.1]), jnp.asarray([2.15]))
    far = polar_cot.encode(cfg, jnp.asarray([1.5]), jnp.asarray([4.0]))
    soft = polar_cot.soft_label(cfg, label, 1.0, 2.0)
    loss = lambda pred: losses.reasoning_loss(10.0 * jax.nn.one_hot(pred, cfg.vocab_size), label, soft)
    hard = lambda pred: losses.reasoning_loss(10.0 * jax.nn.one_hot(pred, cfg.vocab_size), label)
    assert loss(near) < loss(far) and loss(label) < loss(near)
    np.testing.assert_allclose(hard(near), hard(far), rtol=1e-6)  # the one-hot CE cannot tell them apart


def test_text_loss_and_exact_answers_count_only_the_answer_tokens():
    """Logit j predicts token j + 1: the loss is the CE at the answer positions alone, against numpy, and a
    sample's answer is right when each of its answer tokens is the argmax, whatever the question's are."""
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(3, 5, 7)).astype(np.float32)
    tokens = rng.integers(0, 7, size=(3, 5))
    mask = np.array([[0, 0, 0, 1, 1], [0, 0, 1, 0, 0], [0, 0, 0, 0, 0]], bool)
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    nll = [-logp[b, j - 1, tokens[b, j]] for b in range(3) for j in range(1, 5) if mask[b, j]]
    got = losses.text_loss(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask))
    np.testing.assert_allclose(float(got), np.mean(nll), rtol=1e-5)
    assert float(losses.text_loss(jnp.asarray(logits), jnp.asarray(tokens), jnp.zeros((3, 5), bool))) == 0.0
    tokens[0, 1:] = logits[0, :-1].argmax(-1)  # sample 0 right everywhere
    tokens[1, 1:] = (logits[1, :-1].argmax(-1) + 1) % 7  # sample 1 wrong everywhere ...
    tokens[1, 2] = logits[1, 1].argmax()  # ... but at its one answer token
    right = losses.answers_right(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask))
    assert right.tolist() == [True, True, True]  # sample 2 has no answer tokens
    tokens[0, 4] = (logits[0, 3].argmax() + 1) % 7  # one answer token of sample 0 wrong
    right = losses.answers_right(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(mask))
    assert right.tolist() == [False, True, True]
