"""Cell classes, frontier cells, clusters and termination on hand-drawn maps."""

import numpy as np
import pytest

from planning.cells import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    classify,
    disc_kernel,
    thin_free_space,
    unknown_specks,
)
from planning.frontiers import find_frontiers, termination
from planning.settings import PlannerSettings

VALUE = {".": 0.1, "?": 0.5, "#": 0.95}


def draw(rows):
    """'.' free, '?' unknown, '#' occupied; row 0 of the list is grid row 0."""
    return np.array([[VALUE[ch] for ch in r] for r in rows], dtype=np.float64)


def reference_frontier(classes):
    """The definition, cell by cell: free, an unknown 4-neighbour, no occupied 8-neighbour."""
    h, w = classes.shape
    out = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            if classes[i, j] != FREE:
                continue
            four = [(i + a, j + b) for a, b in ((-1, 0), (1, 0), (0, -1), (0, 1))]
            eight = [(i + a, j + b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]
            def inside(c):
                return 0 <= c[0] < h and 0 <= c[1] < w

            unk = any(inside(c) and classes[c] == UNKNOWN for c in four)
            occ = any(inside(c) and classes[c] == OCCUPIED for c in eight)
            out[i, j] = unk and not occ
    return out


def test_classify_thresholds():
    s = PlannerSettings()
    p = np.array([[0.0, 0.17, 0.2999, 0.3, 0.5, 0.7, 0.7001, 0.99, 1.0]])
    got = classify(p, s)[0]
    want = [FREE, FREE, FREE, UNKNOWN, UNKNOWN, UNKNOWN, OCCUPIED, OCCUPIED, OCCUPIED]
    assert got.tolist() == want


@pytest.mark.parametrize(
    "bad, msg",
    [
        (np.zeros(4), "2-D"),
        (np.full((3, 3), np.nan), "non-finite"),
        (np.full((3, 3), 1.5), r"\[0, 1\]"),
    ],
)
def test_bad_map_is_named(bad, msg):
    with pytest.raises(ValueError, match=msg):
        find_frontiers(bad)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="free_below"):
        PlannerSettings(free_below=0.6)
    with pytest.raises(ValueError, match="step_length"):
        PlannerSettings(step_length=0.0)


def test_tiny_map_known_frontier():
    m = draw(
        [
            "########",
            "#......?",
            "#......?",
            "#......?",
            "#....#??",
            "########",
        ]
    )
    fr = find_frontiers(m, PlannerSettings(min_cluster_size=0))
    # (1,6) touches the top wall, (3,6) touches the wall cell (4,5): only (2,6) remains.
    assert np.argwhere(fr.frontier).tolist() == [[2, 6]]
    assert fr.sizes.tolist() == [1]
    assert fr.kept.tolist() == [1]


def test_probability_valued_map_gives_the_same_frontier_as_the_clean_one():
    rng = np.random.default_rng(3)
    clean = np.full((30, 30), 0.5)
    clean[5:25, 5:20] = 0.1
    clean[5:25, 4] = 0.95
    noisy = clean.copy()
    free, occ = clean == 0.1, clean == 0.95
    noisy[free] = rng.uniform(0.01, 0.29, free.sum())
    noisy[occ] = rng.uniform(0.71, 1.0, occ.sum())
    unk = clean == 0.5
    noisy[unk] = rng.uniform(0.31, 0.69, unk.sum())
    a, b = find_frontiers(clean), find_frontiers(noisy)
    np.testing.assert_array_equal(a.frontier, b.frontier)
    assert a.frontier.sum() > 0


def cluster_map():
    """An 18 x 18 free room in a wall ring, unknown outside, with two wall openings."""
    m = np.full((26, 26), VALUE["?"])
    m[3, 3:23] = m[22, 3:23] = m[3:23, 3] = m[3:23, 22] = VALUE["#"]
    m[4:22, 4:22] = VALUE["."]
    m[4:21, 3] = VALUE["?"]  # left opening, rows 4..20: frontier rows 5..19 = 15 cells
    m[6:22, 22] = VALUE["?"]  # right opening, rows 6..21: frontier rows 7..20 = 14 cells
    return m


def test_clusters_sizes_and_the_14_cell_rule():
    fr = find_frontiers(cluster_map())
    want = np.zeros((26, 26), bool)
    want[5:20, 4] = True
    want[7:21, 21] = True
    np.testing.assert_array_equal(fr.frontier, want)
    np.testing.assert_array_equal(fr.frontier, reference_frontier(fr.classes))
    assert sorted(fr.sizes.tolist()) == [14, 15]
    assert len(fr.kept) == 1
    kept = fr.kept[0]
    assert fr.sizes[kept - 1] == 15
    np.testing.assert_allclose(fr.centres[kept - 1], [12.0, 4.0])
    # with the threshold one lower, both survive, largest first
    fr13 = find_frontiers(cluster_map(), PlannerSettings(min_cluster_size=13))
    assert [fr13.sizes[k - 1] for k in fr13.kept] == [15, 14]


def test_open_room_is_one_cluster():
    # a free 2 x 4 patch in unknown space: every free cell is a frontier cell, one cluster
    m = draw(
        [
            "??????",
            "?....?",
            "?....?",
            "??????",
        ]
    )
    fr = find_frontiers(m, PlannerSettings(min_cluster_size=0))
    np.testing.assert_array_equal(fr.frontier, reference_frontier(fr.classes))
    assert fr.frontier.sum() == 8 and fr.sizes.tolist() == [8]


def test_random_blobs_match_the_definition():
    rng = np.random.default_rng(0)
    for _ in range(5):
        base = rng.uniform(size=(8, 8))
        big = np.kron(base, np.ones((5, 5)))  # blocky, so every region is several cells wide
        p = np.where(big < 0.5, 0.1, np.where(big < 0.85, 0.5, 0.95))
        fr = find_frontiers(p)
        np.testing.assert_array_equal(fr.frontier, reference_frontier(fr.classes))


def test_termination():
    closed = draw(
        [
            "#######",
            "#.....#",
            "#.....#",
            "#######",
        ]
    )
    t = termination(find_frontiers(closed))
    assert t.done and t.reason.startswith("no cluster") and t.largest == 0
    t = termination(find_frontiers(cluster_map()))
    assert not t.done and t.largest == 15
    t = termination(find_frontiers(cluster_map()), n_reachable=0)
    assert t.done and t.reason.startswith("unreachable")
    small = find_frontiers(cluster_map(), PlannerSettings(min_cluster_size=15))
    t = termination(small, PlannerSettings(min_cluster_size=15))
    assert t.done and "no cluster has more than 15 cells (largest 15)" in t.reason


def test_disc_and_erosion_by_hand():
    assert disc_kernel(0.5).tolist() == [[1]]
    assert disc_kernel(1.0).tolist() == [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    assert disc_kernel(1.5).tolist() == [[1, 1, 1]] * 3
    classes = np.full((7, 7), FREE, dtype=np.int8)
    classes[0, 3] = OCCUPIED
    thin = thin_free_space(classes, robot_radius=0.2, resolution=0.1)  # 2 cells
    want = np.zeros((7, 7), bool)
    want[2:5, 2:5] = True  # 2 cells away from the grid edge ...
    want[2, 3] = False  # ... and more than 2 from (0, 3)
    np.testing.assert_array_equal(thin, want)


def test_unknown_specks_by_hand():
    # A 2-cell unknown speck in free space, a 5-cell one, a 1-cell one touching a wall cell,
    # and an unknown cell on the border: only the first counts as a speck for max_cells=4.
    rows = ["..............",
            "..??..........",
            ".......???....",
            "........??....",
            "...........?#.",
            "?............."]
    classes = classify(draw(rows))
    got = unknown_specks(classes, 4)
    want = np.zeros(classes.shape, bool)
    want[1, 2:4] = True
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(unknown_specks(classes, 5)[2:4], (classes == UNKNOWN)[2:4])
    assert not unknown_specks(classes, 0).any()


def test_thinning_ignores_unknown_specks_but_not_occupied_ones():
    # A corridor 9 cells wide (rows 1-9) with one unknown cell in its middle: a robot of
    # radius 2 cells passes it only when the speck counts as free. An occupied cell there
    # always blocks.
    classes = np.full((11, 20), FREE, dtype=np.int8)
    classes[0, :] = classes[10, :] = OCCUPIED
    classes[5, 10] = UNKNOWN
    res = 0.1
    plain = thin_free_space(classes, robot_radius=0.25, resolution=res)
    specks = thin_free_space(classes, robot_radius=0.25, resolution=res, speck_cells=4)
    assert not plain[:, 10].any()  # the speck's disc meets the walls' ones: the corridor is cut
    assert plain[3:8, 2:7].all()
    # with the speck ignored the thinned corridor is rows 3-7 over the whole length
    # (columns 2-17: two cells from the grid's left and right edges)
    want = np.zeros_like(specks)
    want[3:8, 2:18] = True
    np.testing.assert_array_equal(specks, want)
    classes[5, 10] = OCCUPIED
    np.testing.assert_array_equal(
        thin_free_space(classes, robot_radius=0.25, resolution=res, speck_cells=4), plain)


def test_occupied_clearance_drops_frontier_cells_near_walls():
    # A free room whose top row borders unknown space; a wall stub of occupied cells sits in
    # the top row at columns 0-1. With clearance 1 the frontier cells start at column 3 (two
    # away from the stub); with clearance 3 at column 5.
    rows = ["??????????????????",
            "##..............",
            "................",
            "................"]
    rows = [r.ljust(18, ".")[:18] for r in rows]
    rows = rows[::-1]  # row 0 of the list is grid row 0: put the unknown row on top
    prob = draw(rows)
    top_free = len(rows) - 2
    for clearance, first in ((1, 3), (3, 5)):
        fr = find_frontiers(prob, PlannerSettings(min_cluster_size=0,
                                                  occupied_clearance=clearance))
        cols = np.nonzero(fr.frontier[top_free])[0]
        assert cols.min() == first, (clearance, cols)
        assert not fr.frontier[:top_free].any()
