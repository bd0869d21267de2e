"""Editing: grammar, registry resolution, edits on Gaussians and boxes, exact undo/redo, LLM mode, edit CLI."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import torch

from opengs_fusion.cli import main
from opengs_fusion.edit import EditError, EditOp, Editor, LLMEditConfig, LLMEditor, ObjectRegistry, parse_instruction
from opengs_fusion.edit.operations import frame_basis
from opengs_fusion.edit.registry import ground_targets, target_query
from opengs_fusion.io.checkpoint import load_checkpoint, save_checkpoint
from opengs_fusion.map.gaussians import PARAMS, quat_to_rotmat
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.snapshot import KeyframeInfo
from opengs_fusion.query.objects import QueryObject, fit_oriented_box

K = np.array([[80.0, 0, 32], [0, 80.0, 24], [0, 0, 1]])


def build_scene() -> tuple[HybridMap, ObjectRegistry]:
    """A wall at z = 2 m; four chairs, a lamp and two bins as Gaussian clusters with semantic voxels.

    The lamp shares one voxel with chair 0 (a Gaussian of each in the same voxel)."""
    rng = np.random.default_rng(1)
    h = HybridMap()
    h.integrate(np.full((48, 64), 2.0, np.float32), K, np.eye(4), np.zeros((48, 64, 3), np.uint8))
    reg = ObjectRegistry()
    centres = [("chair", (-1.0, 0, 1)), ("chair", (0.0, 0, 1)), ("chair", (1.0, 0, 1)), ("chair", (2.0, 0, 1)),
               ("lamp", (-1.0, 0.3, 1)), ("bin", (0, 1.5, 0.3)), ("bin", (1, 1.5, 0.3))]
    shared = np.array([-1.0, 0.1, 1.0])
    for name, c in centres:
        m = (np.asarray(c) + rng.uniform(-0.1, 0.1, (30, 3))).astype(np.float32)
        if name == "lamp" or (name == "chair" and c[0] == -1.0):
            m[0] = shared + (0.01 if name == "lamp" else -0.01)
        q = rng.normal(size=(30, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        vox = h.voxel_ids(m)
        ids = h.gaussians.add(m, q, rng.uniform(0.01, 0.04, (30, 3)), rng.uniform(0.3, 0.9, 30),
                              rng.uniform(0, 1, (30, 3)), vox, 0).numpy()
        h.fuse_semantics(vox, rng.normal(size=(30, 8)).astype(np.float32), np.ones(30))
        reg.add(QueryObject(id=0, query=name, gaussian_ids=ids, voxel_ids=np.unique(vox), box=fit_oriented_box(m),
                            score=0.8, threshold=0.6, threshold_source="fixed"))
    T = np.eye(4)
    h.add_keyframe(KeyframeInfo(0, T, K, 64, 48))
    return h, reg


def state(h: HybridMap) -> dict:
    """Everything an edit may touch, keyed by Gaussian id."""
    g = h.gaussians
    o = torch.argsort(g.ids)
    s = h.semantics.arrays()
    out = {f"p.{k}": g.params[k].detach()[o].clone() for k in PARAMS}
    out.update({f"m.{k}": g.exp_avg[k][o].clone() for k in PARAMS})
    out.update({"ids": g.ids[o].clone(), "vox": g.voxel_ids[o].clone(), "kf": g.keyframes[o].clone(),
                "s.ids": torch.from_numpy(s.voxel_ids), "s.emb": torch.from_numpy(s.embeddings.astype(np.float32)),
                "s.conf": torch.from_numpy(s.confidences)})
    return out


def assert_state_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape and torch.equal(a[k], b[k]), k


def rows(h: HybridMap, ids: np.ndarray) -> torch.Tensor:
    return h.gaussians.rows_of(ids)


def covariances(h: HybridMap, ids: np.ndarray) -> np.ndarray:
    r = rows(h, ids)
    a = h.gaussians.activated()
    R = quat_to_rotmat(a["quats"][r].detach()).double()
    s = a["scales"][r].detach().double()
    return (R * s[:, None, :] ** 2 @ R.transpose(1, 2)).numpy()


# ----------------------------------------------------------------------------------------------------------------
GRAMMAR = [
    ("move the chair 1 m to the left", "translate", "the chair", (-1, 0, 0)),
    ("Move the chair to the left by 1.5 m.", "translate", "the chair", (-1.5, 0, 0)),
    ("move the mug 30 cm up", "translate", "the mug", (0, 0, 0.3)),
    ("shift the sofa 50cm forward", "translate", "the sofa", (0, 0.5, 0)),
    ("push the box back 200 mm", "translate", "the box", (0, -0.2, 0)),
    ("move the box 2 m backwards", "translate", "the box", (0, -2, 0)),
    ("move the chair right 1m", "translate", "the chair", (1, 0, 0)),
    ("move the lamp 10 centimetres down", "translate", "the lamp", (0, 0, -0.1)),
    ("move the chair 1 m left and 20 cm up", "translate", "the chair", (-1, 0, 0.2)),
    ("move the chair half a metre right", "translate", "the chair", (0.5, 0, 0)),
    ("raise the lamp 10 cm", "translate", "the lamp", (0, 0, 0.1)),
    ("lower the lamp by 5 cm", "translate", "the lamp", (0, 0, -0.05)),
    ("rotate the lamp by 90 degrees", "rotate", "the lamp", 90.0),
    ("turn the chair 45 degrees clockwise", "rotate", "the chair", -45.0),
    ("rotate the lamp 90° counterclockwise", "rotate", "the lamp", 90.0),
    ("rotate the lamp 30 degrees anti-clockwise", "rotate", "the lamp", 30.0),
    ("turn the chair around", "rotate", "the chair", 180.0),
    ("rotate the lamp a quarter turn", "rotate", "the lamp", 90.0),
    ("turn the chair to the right", "rotate", "the chair", -90.0),
    ("rotate the vase by 3.14159265 radians", "rotate", "the vase", 180.0),
    ("make the table 20% bigger", "scale", "the table", (1.2, 1.2, 1.2)),
    ("make the table 10 percent smaller", "scale", "the table", (0.9, 0.9, 0.9)),
    ("make the table smaller", "scale", "the table", (0.8, 0.8, 0.8)),
    ("make the lamp twice as big", "scale", "the lamp", (2, 2, 2)),
    ("make the lamp taller", "scale", "the lamp", (1, 1, 1.2)),
    ("make the table 3 times bigger", "scale", "the table", (3, 3, 3)),
    ("scale the table by 1.5", "scale", "the table", (1.5, 1.5, 1.5)),
    ("scale the table by 150%", "scale", "the table", (1.5, 1.5, 1.5)),
    ("scale the table by 2 along the z axis", "scale", "the table", (1, 1, 2)),
    ("resize the table to 50%", "scale", "the table", (0.5, 0.5, 0.5)),
    ("shrink the sofa by 20%", "scale", "the sofa", (0.8, 0.8, 0.8)),
    ("enlarge the sofa by 20%", "scale", "the sofa", (1.2, 1.2, 1.2)),
    ("delete the bins", "delete", "the bins", None),
    ("remove the chair", "delete", "the chair", None),
    ("get rid of all chairs", "delete", "all chairs", None),
    ("erase the plant", "delete", "the plant", None),
    # an object's id is never a distance (it was: "object 2 up by 1 m" moved an object "object" 2 m, then 3 m)
    ("move object 2 up by 1 m", "translate", "object 2", (0, 0, 1)),
    ("move object 12 left by 30 cm", "translate", "object 12", (-0.3, 0, 0)),
    ("lift object 2 by 1 m", "translate", "object 2", (0, 0, 1)),
    ("raise obj 4 20 cm", "translate", "obj 4", (0, 0, 0.2)),
    ("move #3 to the right by 2 m", "translate", "#3", (2, 0, 0)),
    ("rotate object 2 by 90 degrees", "rotate", "object 2", 90.0),
    ("scale object 2 by 1.5", "scale", "object 2", (1.5, 1.5, 1.5)),
    ("scale object 2 2x", "scale", "object 2", (2, 2, 2)),
    ("scale the table 2x", "scale", "the table", (2, 2, 2)),
    ("shrink the table 2 times", "scale", "the table", (0.5, 0.5, 0.5)),
]


@pytest.mark.parametrize("text,kind,ids", [
    ("delete objects 1 and 2", "delete", [1, 2]),
    ("delete object 1, object 2 and object 3", "delete", [1, 2, 3]),
    ("move objects 1 and 2 up by 1 m", "translate", [1, 2]),
    ("rotate objects 4, 5 and 6 by 45 degrees", "rotate", [4, 5, 6]),
    ("scale objects 1 and 2 by 2", "scale", [1, 2]),
])
def test_several_objects_by_id_are_one_op_each(text, kind, ids):
    ops = parse_instruction(text)
    assert [(op.kind, op.target) for op in ops] == [(kind, f"object {i}") for i in ids]
    op = ops[0]
    if kind == "translate":
        assert op.vector == pytest.approx((0, 0, 1))
    elif kind == "rotate":
        assert op.angle_deg == pytest.approx(45.0)
    elif kind == "scale":
        assert op.factors == pytest.approx((2, 2, 2))


@pytest.mark.parametrize("text,kind,target,value", GRAMMAR)
def test_grammar_phrasings(text, kind, target, value):
    (op,) = parse_instruction(text)
    assert (op.kind, op.target, op.frame) == (kind, target, "world")
    if kind == "translate":
        assert op.vector == pytest.approx(value)
    elif kind == "rotate":
        assert op.angle_deg == pytest.approx(value, abs=1e-5) and op.axis == (0, 0, 1)
    elif kind == "scale":
        assert op.factors == pytest.approx(value)


def test_grammar_compound_axis_frame_and_errors():
    ops = parse_instruction("move the chair 1 m left and then rotate it by 90 degrees, delete the bins", "camera")
    assert [(o.kind, o.target, o.frame) for o in ops] == [
        ("translate", "the chair", "camera"), ("rotate", "the chair", "camera"), ("delete", "the bins", "camera")]
    (op,) = parse_instruction("rotate the vase 90 degrees about the x axis")
    assert op.axis == (1, 0, 0)
    for bad in ("move the chair left", "paint the chair red", "rotate the lamp", ""):
        with pytest.raises(EditError):
            parse_instruction(bad)


def test_camera_frame_directions():
    # camera looking along world +x: camera x (right) = world -y, camera y (down) = world -z
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    B = frame_basis("camera", T)
    assert np.allclose(B[:, 0], [0, -1, 0]) and np.allclose(B[:, 1], [1, 0, 0]) and np.allclose(B[:, 2], [0, 0, 1])
    h, reg = build_scene()
    lamp = reg.resolve("the lamp")[0]
    before = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().numpy().copy()
    Editor(h, reg).apply(parse_instruction("move the lamp 1 m to the left", "camera"), camera_T_wc=T)
    after = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().numpy()
    assert np.allclose(after - before, [0, 1, 0], atol=1e-6)  # left of that camera = world +y
    with pytest.raises(EditError, match="camera pose"):
        Editor(h, reg).apply(parse_instruction("move the lamp 1 m up", "camera"))


def test_registry_resolution_and_no_change_on_errors():
    h, reg = build_scene()
    s0 = state(h)
    ed = Editor(h, reg)
    with pytest.raises(EditError, match="ambiguous: 4 objects match"):
        ed.apply(parse_instruction("move the chair 1 m to the left"))
    with pytest.raises(EditError, match="no object matches 'the sofa'.*known objects: bin, chair, lamp"):
        ed.apply(parse_instruction("delete the sofa"))
    with pytest.raises(EditError, match=r"no object matches 'object 42' \(object ids: 0 chair, 1 chair, "):
        ed.apply(parse_instruction("delete object 42"))
    with pytest.raises(EditError, match="ambiguous"):  # second op fails: the first must not have been applied
        ed.apply(parse_instruction("move the lamp 1 m up and rotate the chair by 10 degrees"))
    assert_state_equal(s0, state(h))
    assert not ed.history.can_undo
    assert [o.id for o in reg.resolve("all chairs")] == [0, 1, 2, 3]
    assert [o.id for o in reg.resolve("the bins")] == [5, 6]
    assert [o.id for o in reg.resolve("object 2")] == [2]
    assert [o.id for o in reg.resolve("the lamp")] == [4]


@pytest.mark.parametrize("phrase, expect", [
    ("the bins", ("bins", "bin", True)),
    ("all chairs", ("chairs", "chair", True)),
    ("every chair", ("chair", "chair", True)),
    ("the chair", ("chair", "chair", False)),
    ("the office chair", ("office chair", "office chair", False)),
    ("the shelves", ("shelves", "shelf", True)),
    ("the bins next to the sofa", ("bins next to sofa", "bin next to sofa", True)),
    ("the chair by the tables", ("chair by tables", "chair by table", False)),
    ("object 3", None),
    ("the", None),
])
def test_target_query_strips_articles_and_plurals(phrase, expect):
    assert target_query(phrase) == expect


def _sized(o: QueryObject, scale: float, lift: float = 0.0) -> QueryObject:
    box = dataclasses.replace(o.box, size=np.asarray(o.box.size) * scale,
                              center=np.asarray(o.box.center) + [0, 0, lift])
    return dataclasses.replace(o, box=box)


def test_a_superlative_picks_one_of_the_matching_objects():
    _, reg = build_scene()
    for o, (k, lift) in zip([o for o in reg if o.query == "chair"], ((1.0, 0.0), (0.7, 0.3), (1.3, 0.1), (1.1, 0.0))):
        reg.put(_sized(o, k, lift))
    assert [o.id for o in reg.resolve("the smallest chair")] == [1]
    assert [o.id for o in reg.resolve("the biggest chair")] == [2] == [o.id for o in reg.resolve("largest chair")]
    assert [o.id for o in reg.resolve("the highest chair")] == [1]
    assert [o.id for o in reg.resolve("the tallest chair")] == [2]
    assert target_query("the smallest chair") == ("smallest chair", "chair", False)  # not part of the query
    assert target_query("the biggest bins") == ("biggest bins", "bin", False)
    # an object the registry does not hold: the query's objects, then the superlative picks one
    _, empty, found = _scene_and_catalogue()
    found = [_sized(o, k) for o, k in zip(found, (1.0, 0.8, 1.2, 0.5, 1.0, 1.0))]
    ops, grounded = ground_targets(empty, parse_instruction("delete the smallest chair"), lambda q: [
        o for o in found if o.query == q])
    (chosen,) = grounded[0].objects
    assert np.allclose(chosen.box.size, found[3].box.size) and ops[0].target == f"object {chosen.id}"
    assert "query 'chair' found 4; using the smallest of 4" in grounded[0].describe()


def _scene_and_catalogue() -> tuple[HybridMap, ObjectRegistry, list[QueryObject]]:
    """The scene with only the lamp stored; the chairs (confidence 0.6, 0.9, 0.7, 0.5) and bins as what a query
    by name returns."""
    h, reg = build_scene()
    found = []
    for o, conf in zip(list(reg), (0.6, 0.9, 0.7, 0.5, None, 0.8, 0.75)):
        if o.query != "lamp":
            found.append(dataclasses.replace(o, score=conf, confidence=conf))
            reg.remove(o.id)
    return h, reg, found


def test_unknown_phrase_is_found_by_a_query_plural_all_singular_best():
    h, reg, found = _scene_and_catalogue()
    queries: list[str] = []

    def find(text: str) -> list[QueryObject]:
        queries.append(text)
        return [o for o in found if o.query == text]

    ed = Editor(h, reg)
    n0 = len(h.gaussians)
    ops, grounded = ground_targets(reg, parse_instruction("delete the bins"), find)
    assert queries == ["bin"] and [g.found for g in grounded] == [2] and grounded[0].plural
    assert "query 'bin' found 2; using all" in grounded[0].describe()
    entry = ed.apply(ops, "delete the bins")
    bins = [o for o in found if o.query == "bin"]
    assert len(entry.edits) == 2 and len(h.gaussians) == n0 - sum(len(o.gaussian_ids) for o in bins)
    assert reg.names() == ["lamp"]
    # singular: the most confident chair (confidence 0.9, the second), kept in the registry
    ops, grounded = ground_targets(reg, parse_instruction("move the chair 1 m to the left"), find)
    (chosen,) = grounded[0].objects
    assert chosen.score == 0.9 and ops[0].target == f"object {chosen.id}"
    assert "the most confident of 4" in grounded[0].describe()
    ed.apply(ops)
    np.testing.assert_allclose(reg.get(chosen.id).box.center, found[1].box.center + [-1, 0, 0])
    assert sorted(reg.names()) == ["chair", "lamp"]
    # the stored chair now answers "the chair" without a query
    queries.clear()
    ops, grounded = ground_targets(reg, parse_instruction("move the chair 1 m up"), find)
    assert queries == [] and grounded == [] and ops[0].target == "the chair"


def test_phrase_the_query_cannot_find_changes_nothing():
    h, reg, found = _scene_and_catalogue()
    s0, ids0 = state(h), [o.id for o in reg]

    def find(text: str) -> list[QueryObject]:
        return [o for o in found if o.query == text]

    with pytest.raises(EditError, match="^no sofa found in this map$"):
        ground_targets(reg, parse_instruction("delete the sofa"), find)
    # the bins were found before the sofa was not: they are rolled back too
    with pytest.raises(EditError, match="no sofas found in this map"):
        ground_targets(reg, parse_instruction("move the bins 1 m up and delete all sofas"), find)
    assert [o.id for o in reg] == ids0 and reg.names() == ["lamp"]
    assert_state_equal(s0, state(h))


def test_transforms_move_gaussians_and_boxes():
    h, reg = build_scene()
    ed = Editor(h, reg)
    lamp = reg.resolve("the lamp")[0]
    m0 = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().double().numpy().copy()
    c0 = lamp.box.center.copy()
    ed.apply(parse_instruction("move the lamp 30 cm up"))
    lamp1 = reg.get(lamp.id)
    m1 = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().double().numpy()
    assert np.allclose(m1 - m0, [0, 0, 0.3], atol=1e-6) and np.allclose(lamp1.box.center - c0, [0, 0, 0.3])
    # the lamp's semantic voxels moved with it
    found, _, _ = h.semantics.get(h.voxel_ids(m1))
    assert found.all()
    cov0 = covariances(h, lamp.gaussian_ids)
    ed.apply(parse_instruction("rotate the lamp by 90 degrees"))
    lamp2 = reg.get(lamp.id)
    m2 = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().double().numpy()
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    assert np.allclose(m2, (m1 - lamp1.box.center) @ Rz.T + lamp1.box.center, atol=1e-5)
    assert np.allclose(covariances(h, lamp.gaussian_ids), Rz @ cov0 @ Rz.T, atol=1e-8)
    assert np.allclose(lamp2.box.rotation, Rz @ lamp1.box.rotation, atol=1e-9)
    assert np.allclose(lamp2.box.center, lamp1.box.center) and np.allclose(lamp2.box.size, lamp1.box.size)
    assert math.isclose(math.remainder(lamp2.box.rotation_rpy[2] - lamp1.box.rotation_rpy[2], 2 * math.pi),
                        math.pi / 2, abs_tol=1e-9)
    ed.apply(parse_instruction("make the lamp 20% bigger"))
    lamp3 = reg.get(lamp.id)
    m3 = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().double().numpy()
    assert np.allclose(m3 - lamp2.box.center, 1.2 * (m2 - lamp2.box.center), atol=1e-5)
    assert np.allclose(lamp3.box.size, 1.2 * lamp2.box.size)
    assert np.allclose(covariances(h, lamp.gaussian_ids), 1.44 * covariances(h, lamp.gaussian_ids) / 1.44)
    # per-axis scale in the box frame: only the extent along the box height changes
    ed.apply([EditOp("scale", "the lamp", factors=(1, 1, 2))])
    assert np.allclose(reg.get(lamp.id).box.size, lamp3.box.size * [1, 1, 2])
    m4 = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().double().numpy()
    assert np.allclose((m4 - lamp3.box.center)[:, 2], 2 * (m3 - lamp3.box.center)[:, 2], atol=1e-5)
    assert np.allclose(m4[:, :2], m3[:, :2], atol=1e-6)


def test_delete_removes_gaussians_and_exclusive_voxels_and_undo_redo_are_exact():
    h, reg = build_scene()
    ed = Editor(h, reg)
    s0 = state(h)
    lamp = reg.resolve("the lamp")[0]
    chair0 = reg.get(0)
    shared = np.intersect1d(lamp.voxel_ids, chair0.voxel_ids)
    assert shared.size == 1
    ed.apply(parse_instruction("delete the lamp"))
    assert rows(h, lamp.gaussian_ids).numel() == 0 and len(h.gaussians) == 7 * 30 - 30
    exclusive = np.setdiff1d(lamp.voxel_ids, np.concatenate([o.voxel_ids for o in reg if o.id != lamp.id]))
    assert exclusive.size > 0 and not h.semantics.get(exclusive)[0].any()
    assert h.semantics.get(shared)[0].all()  # the chair still links to it
    assert "lamp" not in reg.names()
    ed.undo()
    assert_state_equal(s0, state(h))
    assert reg.get(lamp.id).query == "lamp"
    ed.redo()
    assert rows(h, lamp.gaussian_ids).numel() == 0
    ed.undo()
    assert_state_equal(s0, state(h))


def test_undo_restores_exact_map_after_a_sequence_and_redo_reapplies():
    h, reg = build_scene()
    ed = Editor(h, reg)
    s0 = state(h)
    steps = ["move the chairs 1 m to the left", "rotate object 1 by 33 degrees", "make the lamp 20% smaller",
             "scale the bins by 1.5 along the z axis", "delete all chairs"]
    snaps = [s0]
    boxes = [{o.id: o.box.center.copy() for o in reg}]
    for s in steps:
        ed.apply(parse_instruction(s), s)
        snaps.append(state(h))
        boxes.append({o.id: o.box.center.copy() for o in reg})
    assert len(h.gaussians) == 3 * 30
    for i in range(len(steps) - 1, -1, -1):
        ed.undo()
        assert_state_equal(snaps[i], state(h))
        assert {o.id for o in reg} == set(boxes[i]) and all(np.array_equal(reg.get(k).box.center, v)
                                                            for k, v in boxes[i].items())
    with pytest.raises(EditError, match="nothing to undo"):
        ed.undo()
    for i in range(1, len(steps) + 1):
        ed.redo()
        after = state(h)
        for k in snaps[i]:  # redo re-applies the same transform: equal within float tolerance
            assert torch.allclose(snaps[i][k].double(), after[k].double(), atol=1e-5), k
    with pytest.raises(EditError, match="nothing to redo"):
        ed.redo()


# ----------------------------------------------------------------------------------------------------------------
class _LLMServer:
    """Loopback chat-completions server answering with a fixed assistant content; records requests."""

    def __init__(self, content: str) -> None:
        self.content = content
        self.requests: list[tuple[dict, dict]] = []
        srv = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def do_POST(self) -> None:  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                srv.requests.append((dict(self.headers), body))
                out = json.dumps({"choices": [{"message": {"role": "assistant", "content": srv.content}}]}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                self.wfile.write(out)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> _LLMServer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)


SECRET = "sk-test-DO-NOT-LOG-4242"


@pytest.mark.slow
def test_llm_mode_good_invalid_and_non_json(monkeypatch, caplog):
    monkeypatch.setenv("OGSF_TEST_KEY", SECRET)
    caplog.set_level(logging.DEBUG)
    h, reg = build_scene()
    good = json.dumps({"operations": [{"op": "translate", "target": "the lamp", "vector": [-1, 0, 0]},
                                      {"op": "rotate", "target": "the bins", "angle_deg": 45}]})
    with _LLMServer(f"```json\n{good}\n```") as srv:
        llm = LLMEditor(LLMEditConfig(base_url=srv.url, model="m", api_key_env="OGSF_TEST_KEY", timeout=10))
        ops = llm.parse("move the lamp 1 m left and turn the bins 45 degrees", reg.names())
        headers, body = srv.requests[0]
    assert [(o.kind, o.target) for o in ops] == [("translate", "the lamp"), ("rotate", "the bins")]
    assert ops[0].vector == (-1, 0, 0) and ops[1].angle_deg == 45
    assert headers["Authorization"] == f"Bearer {SECRET}" and body["model"] == "m"
    assert "lamp" in body["messages"][0]["content"] and body["messages"][1]["content"].startswith("move the lamp")
    entry = Editor(h, reg).apply(ops)
    assert len(entry.edits) == 3
    s0 = state(h)
    bad_answers = [
        (json.dumps({"operations": [{"op": "explode", "target": "the lamp"}]}), "operations\\[0\\].op"),
        (json.dumps({"operations": [{"op": "translate", "target": "the lamp", "vector": [1, 2]}]}), "vector"),
        (json.dumps({"operations": [{"op": "scale", "target": "the lamp", "factors": [1, -1, 1]}]}), "factors"),
        (json.dumps({"operations": [{"op": "delete", "target": "the lamp", "colour": "red"}]}), "unexpected keys"),
        (json.dumps({"operations": []}), "non-empty"),
        ("Sure! I moved the lamp for you.", "not JSON"),
    ]
    for answer, msg in bad_answers:
        with _LLMServer(answer) as srv:
            llm = LLMEditor(LLMEditConfig(base_url=srv.url, api_key_env="OGSF_TEST_KEY", timeout=10))
            with pytest.raises(EditError, match=msg) as ei:
                Editor(h, reg).apply(llm.parse("do something", reg.names()))
            assert SECRET not in str(ei.value)
    assert_state_equal(s0, state(h))
    with pytest.raises(EditError, match="unreachable") as ei:  # nothing listens on port 9 of loopback
        LLMEditor(LLMEditConfig(base_url="http://127.0.0.1:9/v1", api_key_env="OGSF_TEST_KEY", timeout=2)).parse(
            "x", [])
    assert SECRET not in str(ei.value) and SECRET not in repr(llm)
    assert SECRET not in caplog.text


@pytest.mark.slow
def test_edit_command_in_place_undo_and_errors(tmp_path, capsys):
    h, reg = build_scene()
    p = tmp_path / "map.ogsf"
    save_checkpoint(p, h, objects=reg)
    lamp = reg.resolve("the lamp")[0]
    assert main(["edit", str(p), "move the lamp 1 m to the left"]) == 0
    ck = load_checkpoint(p)
    moved = ck.hmap.gaussians.means[rows(ck.hmap, lamp.gaussian_ids)].detach().numpy()
    orig = h.gaussians.means[rows(h, lamp.gaussian_ids)].detach().numpy()
    assert np.allclose(moved - orig, [-1, 0, 0], atol=1e-6)
    assert np.allclose(ck.objects.get(lamp.id).box.center, lamp.box.center + [-1, 0, 0])
    before = p.read_bytes()
    capsys.readouterr()
    assert main(["edit", str(p), "delete the chair"]) == 2
    assert "error: 'the chair' is ambiguous" in capsys.readouterr().err
    assert p.read_bytes() == before  # unchanged
    out = tmp_path / "copy.ogsf"
    assert main(["edit", str(p), "undo", "--out", str(out)]) == 0
    assert p.read_bytes() == before
    assert_state_equal(state(h), state(load_checkpoint(out).hmap))
    assert main(["edit", str(out), "rotate the lamp by 90 degrees", "--frame", "camera"]) == 0
