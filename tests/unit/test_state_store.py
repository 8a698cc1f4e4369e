"""StateStore: atomic JSON persistence with a backup copy."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from vfo_rt.io.state_store import StateStore
from vfo_rt.mission.items import MissionItem


def test_round_trip_and_missing(tmp_path):
    store = StateStore(tmp_path / "state")
    assert store.load("params") is None
    store.save("params", {"VFO_KP": 5.0, "VFO_RATE_HZ": 50})
    assert store.load("params") == {"VFO_KP": 5.0, "VFO_RATE_HZ": 50}
    store.save("params", {"VFO_KP": 6.0})
    assert store.load("params") == {"VFO_KP": 6.0}
    assert (tmp_path / "state" / "params.json.bak").exists()
    assert not [p for p in (tmp_path / "state").iterdir() if p.suffix == ".tmp"]
    store.save("none", None)
    assert store.load("none") is None  # a stored null reads back as None too


def test_mission_items_with_nan_round_trip(tmp_path):
    store = StateStore(tmp_path)
    items = [MissionItem(seq=0, frame=0, command=16, param4=math.nan, x=47.1, y=8.2)]
    store.save("mission", {"items": [dataclasses.asdict(i) for i in items], "current": 0})
    loaded = store.load("mission")
    back = [MissionItem(**d) for d in loaded["items"]]
    assert math.isnan(back[0].param4) and back[0].x == 47.1
    assert dataclasses.replace(back[0], param4=0.0) == dataclasses.replace(items[0], param4=0.0)


@pytest.mark.parametrize(
    "damage",
    [
        lambda b: b[: len(b) // 2],  # truncated mid-write
        lambda b: b"",  # empty file
        lambda b: b.replace(b"2.0", b"3.0"),  # still valid JSON, wrong checksum
        lambda b: b"\x00" * len(b),  # garbage
    ],
)
def test_damaged_main_file_falls_back_to_backup(tmp_path, damage):
    store = StateStore(tmp_path)
    store.save("s", {"v": 1.0})
    store.save("s", {"v": 2.0})
    main = tmp_path / "s.json"
    main.write_bytes(damage(main.read_bytes()))
    assert store.load("s") == {"v": 1.0}
    # the next save must not push the damaged file over the good backup
    store.save("s", {"v": 3.0})
    assert store.load("s") == {"v": 3.0}
    main.unlink()
    assert store.load("s") == {"v": 1.0}


def test_interrupted_between_renames_leaves_backup(tmp_path):
    store = StateStore(tmp_path)
    store.save("s", [1, 2])
    store.save("s", [3])
    (tmp_path / "s.json").unlink()  # as if stopped after main -> .bak, before tmp -> main
    assert store.load("s") == [1, 2]


def test_other_version_is_not_trusted(tmp_path):
    store = StateStore(tmp_path)
    store.save("s", {"a": 1})
    env = json.loads((tmp_path / "s.json").read_text())
    env["version"] = 99
    (tmp_path / "s.json").write_text(json.dumps(env))
    assert store.load("s") is None


def test_bad_names_refused(tmp_path):
    with pytest.raises(ValueError):
        StateStore(tmp_path).save("../x", 1)


def test_mission_items_are_stored_field_for_field():
    """persistence stores item_dicts(items): what dataclasses.asdict gives, in field order,
    and MissionItem(**d) gives the items back."""
    import dataclasses

    from vfo_rt.mission.items import MissionItem, item_dicts

    items = [MissionItem(0, 1, 16, x=0.5, y=-1.25), MissionItem(
        1, 6, 16, current=1, autocontinue=0, param1=1.0, param2=0.05, param3=-2.0,
        param4=float("inf"), x=52.1, y=21.2, z=3.0, mission_type=1)]
    got = item_dicts(items)
    assert got == [dataclasses.asdict(i) for i in items]
    assert [list(d) for d in got] == [[f.name for f in dataclasses.fields(MissionItem)]] * 2
    assert [MissionItem(**d) for d in got] == items
    assert item_dicts([]) == []
