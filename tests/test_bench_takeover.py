"""bench/takeover.py's learned gate and its scores, on pixels whose better candidate is known."""

import torch

from ssnrb.bench import takeover


def _pixels(count: int, informative: bool, seed: int) -> dict:
    """Pixels where the other candidate is the better one exactly where feature 0 is positive (if ``informative``;
    else the features are noise)."""
    generator = torch.Generator().manual_seed(seed)
    features = torch.randn(count, 5, generator=generator)
    other_better = (features[:, 0] > 0) if informative else (torch.rand(count, generator=generator) > 0.5)
    prior = torch.where(other_better, torch.tensor(0.3), torch.tensor(0.1))
    other = torch.where(other_better, torch.tensor(0.05), torch.tensor(0.4))
    return {"features": features, "prior": prior, "direct_b": other, "identity": other.clone(),
            "oracle": torch.zeros(count), "prior_valid": features[:, 1] > -1.0}


def test_the_gate_hands_over_where_its_features_say_and_gains_nothing_from_noise():
    train, test = _pixels(4000, True, 0), _pixels(2000, True, 1)
    picks = takeover.learned_gate(train, test, "direct_b", seed=0, steps=400)
    truth = test["features"][:, 0] > 0
    assert (picks["test"] == truth).float().mean() > 0.97
    scores = takeover._scores(test, {"direct_b": picks["test"], "identity": picks["test"]})
    best = float(torch.minimum(test["prior"], test["direct_b"]).mean())
    assert abs(scores["all"]["best_prior_direct_b"] - best) < 1e-7
    assert scores["all"]["gate_prior_direct_b"] < best + 0.01 < scores["all"]["prior"]
    failed = ~test["prior_valid"]
    assert abs(scores["prior_failed"]["prior"] - float(test["prior"][failed].mean())) < 1e-7
    assert abs(scores["prior_failed_share"] - float(failed.float().mean())) < 1e-7
    # features that say nothing: a gate fitted on the train split gains nothing on test
    train, test = _pixels(4000, False, 2), _pixels(2000, False, 3)
    picks = takeover.learned_gate(train, test, "direct_b", seed=0, steps=400)
    noise = takeover._scores(test, {"direct_b": picks["test"], "identity": picks["test"]})
    assert noise["all"]["gate_prior_direct_b"] > noise["all"]["best_prior_direct_b"] + 0.05
