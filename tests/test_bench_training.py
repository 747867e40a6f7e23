"""bench training's verdict: a setting counts as good as the default within 2 std; its table."""

from ssnrb.bench.stats import mean_std
from ssnrb.bench.training_speed import as_good_as, format_markdown


def test_equal_error_means_within_two_std_of_the_default():
    default = {"r_l1": mean_std([0.050, 0.052, 0.054])}  # std 0.002
    assert as_good_as({"r_l1": mean_std([0.055, 0.055, 0.055])}, default, ("r_l1",))  # +0.003 < 0.004
    assert not as_good_as({"r_l1": mean_std([0.057, 0.057, 0.057])}, default, ("r_l1",))  # +0.005
    assert as_good_as({"r_l1": mean_std([0.040, 0.041, 0.042])}, default, ("r_l1",))  # lower is better
    two = {"l1": mean_std([0.02, 0.02]), "t_l1": mean_std([0.08, 0.08])}
    assert not as_good_as({"l1": mean_std([0.02, 0.02]), "t_l1": mean_std([0.09, 0.09])}, two, ("l1", "t_l1"))


def test_the_table_lists_each_setting_with_its_time_and_verdict():
    cells = {"b": 100.0, "r": 120.0}
    steps = {"crop_none": {"threads_1": {p: dict(cells) for p in ("fp32", "channels_last", "bf16")}}}
    row = {"r_l1": mean_std([0.05, 0.06]), "seconds": 25.0, "as_good_as_default": False}
    result = {"machine": {"torch": "2", "cpu_capability": "AVX2", "cpus": 2, "load_average": (1, 1, 1)},
              "ms_per_step": steps, "seeds": 2, "lr": 2e-3, "convergence": {"b": {"onecycle_250": row}}}
    text = format_markdown(result)
    assert "| crop none | 1 | 100.0 / 120.0 |" in text
    assert "| B (ssnrb, opaque base) | onecycle 250 | 0.0550 ± 0.0071 | - | - | 25.0 | no |" in text
