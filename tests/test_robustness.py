"""Bounded work and nothing lost: edit caps, a linear grammar, edited Gaussians frozen against the running mapper."""

from __future__ import annotations

import time

import numpy as np
import pytest

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.edit import EditError, EditOp, Editor, ObjectRegistry, parse_instruction
from opengs_fusion.edit.grammar import MAX_INSTRUCTION_CHARS, MAX_OPERATIONS
from opengs_fusion.map.gaussians import PARAMS
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.query.objects import QueryObject, fit_oriented_box


def test_instruction_length_cap_is_a_clear_error():
    with pytest.raises(EditError, match="instruction too long"):
        parse_instruction("move the chair 1 m left " + "x" * MAX_INSTRUCTION_CHARS)
    assert parse_instruction("move the chair 1 m left")[0].kind == "translate"


def test_operation_count_cap_in_the_grammar_and_in_the_editor():
    many = " and ".join(["delete the chair"] * (MAX_OPERATIONS + 1))
    with pytest.raises(EditError, match="too many operations"):
        parse_instruction(many)
    assert len(parse_instruction(" and ".join(["delete the chair"] * MAX_OPERATIONS))) == MAX_OPERATIONS
    # the same cap holds for ops from elsewhere (an LLM answer)
    mapper = Mapper(MapperConfig())
    ops = [EditOp("delete", "the chair")] * (MAX_OPERATIONS + 1)
    with pytest.raises(EditError, match="too many operations"):
        Editor(mapper.map, ObjectRegistry()).apply(ops)


def test_trailing_punctuation_strip_is_linear():
    """A long run of "!" that is not at the end cost quadratic time with the old ``[!?.]+$`` regex."""
    from opengs_fusion.edit.grammar import _normalize

    t0 = time.perf_counter()
    assert _normalize("delete the chair " + "!" * 200_000 + " x").endswith("x")  # the old regex: minutes
    assert time.perf_counter() - t0 < 0.5
    assert parse_instruction("delete the chair!!!?.")[0].target == "the chair"


def _rows(mapper: Mapper, ids: np.ndarray) -> dict[str, np.ndarray]:
    r = mapper.map.capture_rows(ids)
    return {"ids": r.ids, **{f"p.{k}": r.params[k] for k in PARAMS}, **{f"m.{k}": r.exp_avg[k] for k in PARAMS}}


def _equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_edited_gaussians_are_frozen_while_mapping_goes_on_and_undo_is_exact():
    """Move an object mid-run: the mapper's later iterations and prunes leave it where the edit put it, and undo
    (after those prunes) restores the pre-edit rows bit-for-bit; the freeze survives a checkpoint."""
    src = SyntheticSource(SyntheticConfig(num_frames=300, width=64, height=48))
    cfg = MapperConfig(keyframe_every=2, keyframe_rotation_deg=360.0, keyframe_translation=100.0,
                       iters_new=3, iters_window=3)  # fmt: skip
    mapper = Mapper(cfg)
    for i in range(4):
        mapper.step(src.frame(i))
    g = mapper.map.snapshot(semantics=False, keyframes=False).gaussians
    ids = g.ids[:40]
    reg = ObjectRegistry()
    reg.add(QueryObject(id=0, query="chair", gaussian_ids=ids, voxel_ids=np.unique(g.voxel_ids[:40]),
                        box=fit_oriented_box(g.means[:40]), score=0.9, threshold=0.6, threshold_source="fixed"))
    before = _rows(mapper, ids)
    ed = Editor(mapper.map, reg)
    ed.apply(parse_instruction("move the chair 10 cm up"))
    moved = _rows(mapper, ids)
    assert not _equal(before, moved)
    others = g.ids[40:]
    others_before = _rows(mapper, others)
    for i in range(4, 10):
        mapper.step(src.frame(i))
    assert _equal(_rows(mapper, ids), moved), "the mapper changed or pruned edited Gaussians"
    assert not _equal(_rows(mapper, others), others_before), "the rest of the map was not optimised at all"
    ed.undo()
    assert _equal(_rows(mapper, ids), before)
    ed.redo()
    assert _equal(_rows(mapper, ids), moved)
    from opengs_fusion.map.hybrid import HybridMap

    h2 = HybridMap(mapper.map.tsdf_config)
    h2.load_state(mapper.map.export_state())
    assert np.array_equal(h2.frozen_ids, np.sort(ids))
