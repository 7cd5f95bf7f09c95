"""The shipped Plug-in Gait (Vicon full body, 39 markers) layout: it loads on the free body, has PiG's
labels and cmu41's joints, places its own sites where PiG puts them, and CMU-named takes still match
it through its label aliases; a real PiG take of the c3d.org suite (../shared/data/c3d-suite) matches."""

from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout
from noisetail_addon.core.layouts.matching import layout_aliases, marker_columns
from noisetail_addon.core.layouts.sites import place_site

PIG = ("LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAK LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM RWRA "
       "RWRB RFIN LASI RASI LPSI RPSI LTHI LKNE LTIB LANK LHEE LTOE RTHI RKNE RTIB RANK RHEE RTOE").split()
CMU41 = ("LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAC LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM "
         "RWRA RWRB RFIN LFWT RFWT LBWT RBWT LTHI LKNE LSHN LANK LHEE LTOE LMT5 RTHI RKNE RSHN RANK RHEE RTOE RMT5").split()
SUITE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "c3d-suite"
PIG_TAKE = SUITE / "sample_32" / "vicon_zerowire.c3d"  # Vicon Nexus 1.6, SUBJECTS:MARKER_SETS 'PlugInGait'


@pytest.fixture(scope="module")
def body():
    return load_body()


@pytest.fixture(scope="module")
def layout(body):
    return load_layout("plug_in_gait", body)


def test_loads_by_name_with_pig_labels_and_cmu41_joints(body, layout):
    assert layout.name == "plug_in_gait" and layout.body == body.name
    assert layout.marker_labels == PIG and layout.num_markers == 39
    assert layout.joints == load_layout("cmu41").joints
    assert layout.landmark_labels == PIG + layout.joints
    assert len(set(layout.vertex_ids.tolist())) == 39
    assert "Plug-in Gait" in layout.description and "Vicon" in layout.description


def test_cmu_and_old_pig_names_resolve_through_the_aliases(layout):
    aliases = layout_aliases(layout)
    for pig, cmu in {"LASI": "LFWT", "RASI": "RFWT", "LPSI": "LBWT", "RPSI": "RBWT", "LTIB": "LSHN",
                     "RTIB": "RSHN", "RBAK": "RBAC", "LFRM": "LFRA", "RFRM": "RFRA"}.items():
        assert cmu in aliases[pig], pig
    # A CMU-41-labeled take (subject prefixes already stripped, any case) matches every PiG marker ...
    columns = marker_columns(layout, [label.lower() for label in CMU41])
    assert all(c >= 0 for c in columns)
    assert [CMU41[c] for c in columns][PIG.index("LASI")] == "LFWT"
    assert [CMU41[c] for c in columns][PIG.index("RBAK")] == "RBAC"
    # ... and a PiG take's own names win over aliases; LFRA (older PiG) stands in for LFRM.
    labels = PIG[:12] + ["LFRA"] + PIG[13:] + ["LFWT"]
    columns = marker_columns(layout, labels)
    assert columns[PIG.index("LASI")] == labels.index("LASI") and columns[PIG.index("LFRM")] == 12


def test_own_sites_follow_their_rules_and_pig_anatomy(body, layout):
    placement = layout.extra["placement"]
    rest_vertices, rest_joints = body.shaped_vertices()[0], body.rest_joints()[0]
    dominant = np.argmax(body.weights, axis=1)
    ruled = {label: p["rule"] for label, p in placement.items() if "rule" in p}
    assert set(ruled) == {"LASI", "RASI", "LPSI", "RPSI", "LTHI", "RTHI", "LTIB", "RTIB"}
    vertex = dict(zip(layout.marker_labels, layout.vertex_ids.tolist()))
    for label, rule in ruled.items():
        assert place_site(body, rest_vertices, rest_joints, dominant, {"label": label, **rule}) == vertex[label]
    cmu = {m.label: m for m in load_layout("cmu41").markers}
    for m in layout.markers:
        if "from_cmu41" in placement[m.label]:
            src = cmu[placement[m.label]["from_cmu41"]]
            assert (m.vertex, m.distance_from_skin, m.offset) == (src.vertex, src.distance_from_skin, src.offset)
    pos = dict(zip(layout.marker_labels, LayoutLandmarks(body, layout).compute().markers[0]))
    joint = dict(zip(body.joint_names, rest_joints))
    for side, name in (("L", "left"), ("R", "right")):
        sign = 1 if side == "L" else -1  # the body's left is +x
        asi, psi, thi, tib = (pos[side + s] for s in ("ASI", "PSI", "THI", "TIB"))
        hip, knee, ankle = (joint[f"{name}_{j}"] for j in ("hip", "knee", "ankle"))
        assert asi[1] > hip[1] and asi[2] > hip[2] + 0.05 and sign * asi[0] > 0.07  # ASIS: above, in front
        assert psi[1] > hip[1] and psi[2] < joint["pelvis"][2] - 0.05 and 0.02 < sign * psi[0] < 0.07
        assert knee[1] < thi[1] < (hip[1] + knee[1]) / 2 and sign * (thi[0] - knee[0]) > 0.02  # lower lateral third
        assert ankle[1] < tib[1] < (knee[1] + ankle[1]) / 2 and sign * (tib[0] - ankle[0]) > 0.02
    assert 0.15 < np.linalg.norm(pos["LASI"] - pos["RASI"]) < 0.3
    assert 0.05 < np.linalg.norm(pos["LPSI"] - pos["RPSI"]) < 0.13


@pytest.mark.skipif(not PIG_TAKE.is_file(), reason=f"c3d.org sample suite not present ({PIG_TAKE})")
def test_a_suite_pig_take_matches_the_layout(layout):
    from noisetail_addon.core.io import read_take

    take = read_take(PIG_TAKE)
    columns = marker_columns(layout, take.labels)
    assert sum(c >= 0 for c in columns) >= 30
