import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from racelog.model.features import FEATURE_NAMES, FeatureTable
from racelog.model.track import load_map, parse_map

DIRS = {"n": (0, -1), "ne": (1, -1), "e": (1, 0), "se": (1, 1),
        "s": (0, 1), "sw": (-1, 1), "w": (-1, 0), "nw": (-1, -1)}  # fmt: skip


def naive(track, x, y, vx, vy):
    out = [x, y, vx, vy]
    for name in FEATURE_NAMES[4:12]:
        dx, dy = DIRS[name[5:]]
        k = 1
        while not track.is_wall(x + k * dx, y + k * dy):
            k += 1
        out.append(k)
    best = None
    for gx, gy in track.goal_cells.tolist():  # row-major order: the first nearest wins
        d = abs(gx - x) + abs(gy - y)
        if best is None or d < best[2]:
            best = (gx - x, gy - y, d)
    return out + list(best)


def test_names_and_order():
    assert FEATURE_NAMES == (
        "x", "y", "vx", "vy", "wall_n", "wall_ne", "wall_e", "wall_se", "wall_s",
        "wall_sw", "wall_w", "wall_nw", "goal_dx", "goal_dy", "goal_dist",
    )  # fmt: skip


def test_hand_worked_small_map():
    t = parse_map("dim: 3 4\nxs.g\n....\nxx.x\n")
    f = FeatureTable(t).of_states(np.array([[1, 1, 2, -1]]))[0]
    # from (1, 1): n -> (1, 0) is 's' free, (1, -1) off map: 2; ne -> (2, 0) free, (3, -1): 2
    # e -> (2,1),(3,1) free, (4,1) off: 3; se -> (2, 2) free, (3, 3) off: 2; s -> (1, 2) wall: 1
    # sw -> (0, 2) wall: 1; w -> (0, 1) free, (-1, 1): 2; nw -> (0, 0) wall: 1
    assert f.tolist() == [1, 1, 2, -1, 2, 2, 3, 2, 1, 1, 2, 1, 2, -1, 3]


def test_nearest_goal_tie_takes_first_in_row_major_order():
    t = parse_map("dim: 3 3\ng.g\n.s.\ng.g\n")
    f = FeatureTable(t).of_states(np.array([[1, 1, 0, 0]]))[0]
    assert f[12:].tolist() == [-1, -1, 2]


@given(st.sampled_from(["barto-big", "barto-small", "ring", "maze", "pocket"]), st.data())
def test_table_matches_naive(name, data):
    t = load_map(name)
    cells = t.spawn_cells
    i = data.draw(st.integers(0, len(cells) - 1))
    x, y = (int(v) for v in cells[i])
    vx, vy = data.draw(st.integers(-9, 9)), data.draw(st.integers(-9, 9))
    got = FeatureTable(t)(np.array([x]), np.array([y]), np.array([vx]), np.array([vy]))[0]
    assert got.tolist() == naive(t, x, y, vx, vy)


def test_batched_features_dtype_and_off_map_positions():
    t = load_map("barto-small")
    ft = FeatureTable(t)
    f = ft(np.array([-3, 40]), np.array([5, 5]), np.array([-3, 6]), np.array([0, 0]))
    assert f.dtype == np.float32 and f.shape == (2, 15)
    assert f[0, :4].tolist() == [-3, 5, -3, 0]  # raw state kept, cell features clipped
    assert f[0, 4:].tolist() == ft.cell[5, 0].tolist()
