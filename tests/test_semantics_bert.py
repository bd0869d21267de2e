"""The plain-torch BERT sentence encoder against sentence-transformers on the packaged all-MiniLM-L6-v2."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from opengs_fusion.semantics.base import ModelError
from opengs_fusion.semantics.bert import BertSentenceEncoder, is_bert_mean_folder
from opengs_fusion.semantics.minilm import MiniLMTextEncoder, load_minilm, minilm_model_path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

TEXTS = ["a photo of a chair", "a photo of a trash can", "pictures on the wall", "something to sit on", "Sofa",
         "a photo of a potted plant next to the window, with a long description that runs on " * 12, "x", ""]


def test_matches_sentence_transformers() -> None:
    """Same embeddings as sentence-transformers (its own model class) to 1e-5, batched with padding or one by one,
    long texts truncated at the folder's 256 tokens like it does."""
    from sentence_transformers import SentenceTransformer

    folder = minilm_model_path()
    ref = SentenceTransformer(str(folder), device="cpu").encode(TEXTS, convert_to_numpy=True,
                                                                   normalize_embeddings=True)
    ours = BertSentenceEncoder(folder)
    assert ours.dim == 384 and ours.max_length == 256
    got = ours.encode(TEXTS, batch_size=3)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    one = np.concatenate([ours.encode([t]) for t in TEXTS])
    np.testing.assert_allclose(one, ref, atol=1e-5)
    assert ours.encode([]).shape == (0, 384)


def test_the_text_encoder_runs_without_sentence_transformers() -> None:
    """The packaged folder is read by this module, so encoding imports neither sentence-transformers nor sklearn."""
    import subprocess
    import sys

    code = ("import sys; from opengs_fusion.semantics.minilm import MiniLMTextEncoder; "
            "e = MiniLMTextEncoder(); v = e.encode_text(['chair']); "
            "print(v.shape, 'sentence_transformers' in sys.modules, 'sklearn' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(1,", "384)", "False", "False"]


def test_other_folders_are_left_to_sentence_transformers(tmp_path: Path) -> None:
    folder = tmp_path / "model"
    shutil.copytree(minilm_model_path(), folder)
    cfg = json.loads((folder / "1_Pooling" / "config.json").read_text())
    (folder / "1_Pooling" / "config.json").write_text(json.dumps({**cfg, "pooling_mode_mean_tokens": False,
                                                                  "pooling_mode_cls_token": True}))
    assert is_bert_mean_folder(minilm_model_path()) and not is_bert_mean_folder(folder)
    with pytest.raises(ModelError, match="not a BERT mean-pooling"):
        BertSentenceEncoder(folder)
    model = load_minilm(folder)  # CLS pooling: sentence-transformers' own model, not this module's
    assert type(model).__name__ == "SentenceTransformer"
    v = MiniLMTextEncoder(model_path=folder).encode_text(["chair"])
    assert v.shape == (1, 384) and abs(float(np.linalg.norm(v)) - 1.0) < 1e-5
