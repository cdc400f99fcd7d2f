import subprocess
import sys

import numpy as np
import pytest

from racelog.model.track import GOAL, START, WALL, MapError, load_map, parse_map, shipped_maps


def test_shipped_maps_load_by_name():
    names = shipped_maps()
    for required in ("barto-small", "barto-big", "ring", "maze"):
        assert required in names
    big = load_map("barto-big")
    assert (big.height, big.width) == (33, 30)
    assert big.name == "barto-big"


def test_coordinates_x_is_column_y_is_row():
    t = parse_map("dim: 2 3\nxsg\n...\n")
    assert t.grid[0, 0] == WALL and t.is_wall(0, 0)
    assert t.grid[0, 1] == START and t.start_cells.tolist() == [[1, 0]]
    assert t.grid[0, 2] == GOAL and t.goal_cells.tolist() == [[2, 0]]
    assert t.is_wall(-1, 1) and t.is_wall(3, 0) and t.is_wall(0, 2)  # off the map
    assert not t.is_wall(0, 1)
    assert sorted(map(tuple, t.spawn_cells.tolist())) == [(0, 1), (1, 0), (1, 1), (2, 1)]


@pytest.mark.parametrize(
    "text, where, what",
    [
        ("dim: 2 3\nxs.\n", "m:3:1", "announces 2 rows, found 1"),
        ("dim: 1 3\nxsg\n...\n", "m:3:1", "announces 1 rows, found 2"),
        ("dim: 2 3\nxsg\n..\n", "m:3:3", "row has 2 characters"),
        ("dim: 2 3\nxsg\n....\n", "m:3:4", "row has 4 characters"),
        ("dim: 2 3\nxsg\n.q.\n", "m:3:2", "unknown character 'q'"),
        ("dim: 2 3\nx.g\n...\n", "m:2:1", "no start cell"),
        ("dim: 2 3\nxs.\n...\n", "m:2:1", "no goal cell"),
        ("dim 2 3\nxsg\n...\n", "m:1:1", "expected a first line"),
        ("", "m:1:1", "empty map file"),
    ],
)
def test_malformed_maps_name_file_line_column(text, where, what):
    with pytest.raises(MapError) as info:
        parse_map(text, name="m")
    msg = str(info.value)
    assert msg.startswith(where + ":"), msg
    assert what in msg
    assert "\n" not in msg


def test_unknown_map_lists_shipped():
    with pytest.raises(MapError, match="no such map file or shipped map.*barto-big"):
        load_map("no-such-map")


def test_cli_malformed_map_is_one_line_without_traceback(tmp_path):
    bad = tmp_path / "bad.track"
    bad.write_text("dim: 2 3\nxsg\n..\n")
    proc = subprocess.run(
        [sys.executable, "-m", "racelog", "map", str(bad)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"racelog: error: {bad}:3:3: row has 2 characters, 'dim' announces 3"
    ]
    assert "Traceback" not in proc.stderr


def test_sha256_tracks_text():
    a = parse_map("dim: 1 2\nsg\n")
    b = parse_map("dim: 1 2\nsg\n")
    c = parse_map("dim: 1 3\ns.g\n")
    assert a.sha256 == b.sha256 != c.sha256
    assert isinstance(np.asarray(a.grid).sum(), np.integer)
