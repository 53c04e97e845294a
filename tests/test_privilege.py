"""Privilege settings of a run: defaults, auto values, and the combinations that cannot be honoured."""
import pytest

from ledger_jax.privilege import PrivilegeError, resolve


def test_defaults_and_auto_values():
    p = resolve("ledger", "scripted", accelerator=False)
    assert (p.perception, p.on_defer, p.transcript_error_rate, p.captioner) == ("pixels", "hold", 0.0, "event_log")
    assert (p.perception_res, p.perception_every, p.perception_shadows) == (128, 4, False)   # the CPU's frames
    g = resolve("tracker-only", "pi05", accelerator=True)
    assert (g.perception, g.perception_res, g.perception_every, g.perception_shadows) == ("pixels", 256, 1, True)
    assert resolve("ledger", "scripted", False, perception_shadows="on").perception_shadows
    assert resolve("oracle", "scripted", accelerator=False).perception == "oracle"
    assert resolve("none", "scripted", False, perception="oracle", on_defer="oracle").on_defer == "oracle"
    assert resolve("ledger", "scripted", False, perception_res=192, perception_every=2).perception_res == 192


@pytest.mark.parametrize("kw,match", [
    (dict(perception="pixel"), r"field 'perception': unknown value 'pixel'; valid: auto, oracle, pixels \(closest: 'pixels'\)"),
    (dict(on_defer="expert"), r"field 'on_defer': unknown value 'expert'; valid: oracle, hold"),
    (dict(policy="pi05", on_defer="oracle"), r"field 'on_defer' = 'oracle' with field 'policy' = 'pi05'"),
    (dict(planner="oracle", perception="pixels"), r"field 'perception' = 'pixels' with field 'planner' = 'oracle'"),
    (dict(transcript_error_rate=1.5), r"field 'transcript_error_rate'"),
    (dict(captioner="vlm"), r"field 'captioner' = 'vlm' needs field 'vlm_model'"),
    (dict(captioner="video"), r"field 'captioner': unknown value 'video'"),
    (dict(perception_res=100), r"field 'perception_res'"),
    (dict(perception_every=-1), r"field 'perception_every'"),
    (dict(perception_shadows="yes"), r"field 'perception_shadows': unknown value 'yes'; valid: auto, on, off"),
])
def test_errors_name_the_fields(kw, match):
    args = dict(planner="ledger", policy="scripted", accelerator=False)
    args.update(kw)
    with pytest.raises(PrivilegeError, match=match):
        resolve(**args)
