"""docs/paper-settings.md and configs/paper.yaml say the same thing: every setting the paper run uses has a row with
the preset's value, and every row names a setting the preset has."""

import re
from pathlib import Path

import yaml

from lift_core.config import TrajectorySettings, load_config

REPO = Path(__file__).resolve().parent.parent

NOT_USED = ("name", "render", "scene", "distortion")      # the table says these sections are not used by this run


def _leaves(data: dict, prefix: str = ""):
    for key, value in data.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _table_rows() -> dict[str, str]:
    text = (REPO / "docs" / "paper-settings.md").read_text()
    section = text[text.index("## Every setting"):text.index("## The `paper-viewcrafter` preset")]
    rows = re.findall(r"^\| `([a-z0-9_.]+)` \| `([^`]*)` \|", section, flags=re.M)
    assert len(rows) == len({key for key, _ in rows}), "a setting is listed twice"
    return dict(rows)


def _parse(cell: str):
    value = yaml.safe_load(cell)
    if isinstance(value, str):          # YAML 1.1 reads 1e-3 as a string
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return abs(a - b) <= 1e-12 * max(1.0, abs(b))
    return a == b


def test_every_setting_of_the_paper_preset_is_in_the_table_with_its_value():
    config = load_config("paper")
    rows = _table_rows()
    assert rows.pop("trajectory") == "official" and config.trajectory == TrajectorySettings.model_validate("official")
    settings = {key: value for key, value in _leaves(config.model_dump(mode="json"))
                if key.split(".")[0] not in NOT_USED and not key.startswith("trajectory.")}
    assert sorted(set(settings) - set(rows)) == [], "settings of the preset missing from docs/paper-settings.md"
    assert sorted(set(rows) - set(settings)) == [], "rows of docs/paper-settings.md that are no setting"
    wrong = {key: (rows[key], settings[key]) for key in settings if not _same(_parse(rows[key]), settings[key])}
    assert wrong == {}, "table value != preset value"


def test_the_table_would_catch_a_drifted_value():
    # The same comparison on a preset with one value changed finds exactly that value.
    rows = _table_rows()
    drifted = load_config("paper").model_dump(mode="json")
    drifted["generation"]["motionctrl"]["speed"] = 1.0
    settings = dict(_leaves(drifted))
    assert [k for k in rows if k != "trajectory" and not _same(_parse(rows[k]), settings[k])] == \
        ["generation.motionctrl.speed"]


def _variant_rows() -> dict[str, str]:
    text = (REPO / "docs" / "paper-settings.md").read_text()
    section = text[text.index("## The `paper-viewcrafter` preset"):]
    return dict(re.findall(r"^\| `([a-z0-9_.]+)` \| `([^`]*)` \|", section, flags=re.M))


def test_the_viewcrafter_variant_differs_from_the_paper_preset_exactly_where_its_table_says():
    from lift_core.trajectory import plan_trajectory

    variant, paper = load_config("paper-viewcrafter"), load_config("paper")
    # The paper matches ViewCrafter's clips as it matches MotionCtrl's: "\dustthreer", the macro its source defines
    # as MASt3R (issue 46's reading of the paper's LaTeX source); the published pipeline matches with MASt3R
    # (AbrahamYabo/LiftImage3D, mast3r/calc_pose_inthewild_motionctrl.py).
    assert variant.matching == paper.matching and variant.matching.backend == "mast3r"
    assert variant.matching.image_size == 448
    rows = _variant_rows()
    assert rows.pop("trajectory") == "viewcrafter"
    ours, theirs = (dict(_leaves(c.model_dump(mode="json"))) for c in (variant, paper))
    differ = {key for key in ours if ours[key] != theirs[key] and key != "name" and not key.startswith("trajectory.")}
    assert differ == set(rows)
    assert {key: _parse(rows[key]) for key in rows} == {key: ours[key] for key in rows}
    # The official tree of clips, 25 frames each, in ViewCrafter's ranges: orbits within its phi of +-45 degrees
    # (configs/infer_config.py) and translations within 0.45 of the centre pixel's depth.
    long, official = plan_trajectory(variant.trajectory), plan_trajectory(paper.trajectory)
    assert [c.id for c in long.clips] == [c.id for c in official.clips]
    assert all(len(c.views) == 25 for c in long.clips) and long.num_views == 385
    assert variant.trajectory == TrajectorySettings.model_validate("viewcrafter")
    for direction in variant.trajectory.directions:
        reach = direction.step * 24
        assert reach <= 45 if direction.motion == "orbit" else reach <= 0.45
