"""Language-guided editing: structured edit ops on objects, an instruction grammar, an LLM front end, undo/redo."""

from opengs_fusion.edit.grammar import parse_instruction
from opengs_fusion.edit.history import EditHistory, Editor, HistoryEntry
from opengs_fusion.edit.llm import LLMEditConfig, LLMEditor, parse_answer, validate_operations
from opengs_fusion.edit.operations import AppliedEdit, EditError, EditOp, frame_basis
from opengs_fusion.edit.registry import ObjectRegistry, singular

__all__ = [
    "AppliedEdit",
    "EditError",
    "EditHistory",
    "EditOp",
    "Editor",
    "HistoryEntry",
    "LLMEditConfig",
    "LLMEditor",
    "ObjectRegistry",
    "frame_basis",
    "parse_answer",
    "parse_instruction",
    "singular",
    "validate_operations",
]
