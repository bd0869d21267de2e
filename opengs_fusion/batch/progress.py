"""The batch command's progress bars: one overall bar (scenes finished) and one bar per running job (frames
mapped, then the evaluation stage), fed by the ``progress.json`` each job writes into its partial folder (so the
same board follows local processes and Ray tasks on shared storage)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from opengs_fusion.batch.job import PROGRESS_NAME, partial_dir
from opengs_fusion.batch.spec import SceneSpec


class ProgressBoard:
    """tqdm bars on stderr; call the board with a finished scene's result row, or None to refresh.

    Args:
        out: the batch folder. scenes: the scenes of the run. enabled: False draws nothing.
    """

    def __init__(self, out: Path, scenes: Sequence[SceneSpec], enabled: bool = True) -> None:
        from tqdm import tqdm

        self._tqdm = tqdm
        self.out, self.enabled = Path(out), enabled
        self.names = [s.name for s in scenes]
        self.overall = tqdm(total=len(scenes), desc="scenes", unit="scene", position=0, disable=not enabled)
        self.bars: dict[str, Any] = {}
        self.finished: dict[str, str] = {}

    def _read(self, name: str) -> dict[str, Any] | None:
        try:
            data = json.loads((partial_dir(self.out, name) / PROGRESS_NAME).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    def _free_position(self) -> int:
        used = {b.pos for b in self.bars.values()}
        return next(p for p in range(1, len(self.names) + 2) if p not in used and -p not in used)

    def refresh(self) -> None:
        """Create, advance or close the per-job bars from the progress files."""
        if not self.enabled:
            return
        for name in self.names:
            if name in self.finished:
                continue
            prog = self._read(name)
            if prog is None:
                continue
            bar = self.bars.get(name)
            if bar is None:
                bar = self._tqdm(total=int(prog.get("total") or 0), desc=name, unit="frame",
                                 position=self._free_position(), leave=False)
                self.bars[name] = bar
            frames, stage = int(prog.get("frames") or 0), str(prog.get("stage", ""))
            if (frames, stage) != (bar.n, bar.postfix):
                bar.n = frames
                bar.set_postfix_str(stage, refresh=False)
                bar.refresh()

    def __call__(self, result: dict[str, Any] | None) -> None:
        if result is None:
            self.refresh()
            return
        name = str(result.get("name"))
        self.finished[name] = str(result.get("status"))
        bar = self.bars.pop(name, None)
        if bar is not None:
            bar.close()
        failed = sum(1 for s in self.finished.values() if s != "ok")
        self.overall.set_postfix({"ok": len(self.finished) - failed, "failed": failed}, refresh=False)
        self.overall.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars.clear()
        self.overall.close()


__all__ = ["ProgressBoard"]
