"""CLIPSeg heatmaps (Hugging Face transformers) from a local model directory.

The directory is what `save_pretrained` writes, or a download of CIDAS/clipseg-rd64-refined:
`config.json` (model_type "clipseg"), weights (`model.safetensors` or `pytorch_model.bin`),
the image processor config and the tokenizer files. Nothing is fetched from the network.

Each frame's heatmap is the sigmoid of its own logits, resized back to the frame size
(bilinear). SINGER instead rescales logits by a running min/max over every frame seen so far,
which makes a frame's heatmap depend on the frames before it; a per-frame sigmoid does not.

`write_random_clipseg` saves a randomly initialized CLIPSeg with a working processor (a
byte-level tokenizer with no merges), so tests and benchmarks exercise the real loading and
inference path without downloadable weights.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from singer.perception.errors import PerceptionConfigError

WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin", "model.safetensors.index.json")
PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")
TOKENIZER_FILES = ("tokenizer.json", "vocab.json")

HOW_TO_GET_WEIGHTS = (
    "get the weights on a machine with internet access, e.g. "
    "`huggingface-cli download CIDAS/clipseg-rd64-refined --local-dir /path/to/clipseg-rd64-refined`, "
    "copy the folder here and set perception.clipseg.path to it"
)


def check_clipseg_dir(path: str | os.PathLike) -> Path:
    """The directory as a Path if it holds a CLIPSeg model and processor; else raise."""
    root = Path(path).expanduser()
    if not root.is_dir():
        raise PerceptionConfigError(f"CLIPSeg directory {root} does not exist; {HOW_TO_GET_WEIGHTS}")
    config_path = root / "config.json"
    if not config_path.is_file():
        raise PerceptionConfigError(f"{root} has no config.json, so it is not a CLIPSeg model; {HOW_TO_GET_WEIGHTS}")
    try:
        model_type = json.loads(config_path.read_text()).get("model_type")
    except (json.JSONDecodeError, AttributeError) as error:
        raise PerceptionConfigError(f"{config_path} is not a valid model config ({error}); {HOW_TO_GET_WEIGHTS}") from error
    if model_type != "clipseg":
        raise PerceptionConfigError(
            f"{config_path} describes a {model_type!r} model, not CLIPSeg; {HOW_TO_GET_WEIGHTS}"
        )
    missing = []
    if not any((root / name).is_file() for name in WEIGHT_FILES):
        missing.append("weights (" + " or ".join(WEIGHT_FILES[:2]) + ")")
    if not any((root / name).is_file() for name in PROCESSOR_FILES):
        missing.append("image processor config (preprocessor_config.json)")
    if not any((root / name).is_file() for name in TOKENIZER_FILES):
        missing.append("tokenizer (tokenizer.json or vocab.json + merges.txt)")
    if missing:
        raise PerceptionConfigError(f"CLIPSeg directory {root} lacks {', '.join(missing)}; {HOW_TO_GET_WEIGHTS}")
    return root


class ClipSegBackend:
    """Batched CLIPSeg inference on RGB frames for a text query."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu", batch_size: int = 8):
        if batch_size <= 0:
            raise PerceptionConfigError(f"CLIPSeg batch_size must be positive, got {batch_size}")
        self.path = check_clipseg_dir(path)
        self.device = device
        self.batch_size = int(batch_size)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        import torch
        from transformers import CLIPSegForImageSegmentation, CLIPSegProcessor

        self._torch = torch
        try:
            self.processor = CLIPSegProcessor.from_pretrained(str(self.path), local_files_only=True)
            self.model = CLIPSegForImageSegmentation.from_pretrained(str(self.path), local_files_only=True)
        except (OSError, ValueError, KeyError) as error:
            raise PerceptionConfigError(f"cannot load CLIPSeg from {self.path}: {error}; {HOW_TO_GET_WEIGHTS}") from error
        self.model.to(device).eval()
        self._text_cache: dict[str, object] = {}

    def _query_embedding(self, query: str):
        """CLIPSeg's conditional embedding (1, projection_dim) of the query, cached."""
        cached = self._text_cache.get(query)
        if cached is not None:
            return cached
        tokens = self.processor.tokenizer([query], padding=True, return_tensors="pt")
        with self._torch.no_grad():
            embedding = self.model.get_conditional_embeddings(
                batch_size=1,
                input_ids=tokens["input_ids"].to(self.device),
                attention_mask=tokens["attention_mask"].to(self.device),
            )
        self._text_cache[query] = embedding
        return embedding

    def heatmaps(self, rgb: np.ndarray, query: str) -> np.ndarray:
        """Per-frame sigmoid heatmaps (B, H, W) float32 in [0, 1] for frames (B, H, W, 3) uint8."""
        if not isinstance(query, str) or not query.strip():
            raise PerceptionConfigError(f"CLIPSeg needs a non-empty text query, got {query!r}")
        return self.heatmaps_rows(rgb, [query] * int(np.shape(rgb)[0] if np.ndim(rgb) == 4 else 0))

    def heatmaps_rows(self, rgb: np.ndarray, queries) -> np.ndarray:
        """As `heatmaps`, one query per frame: each chunk of `batch_size` frames is one
        forward, every frame conditioned on its own query's embedding."""
        import cv2

        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise PerceptionConfigError(f"CLIPSeg frames must be uint8 (B, H, W, 3), got {rgb.dtype} {rgb.shape}")
        queries = list(queries)
        if len(queries) != rgb.shape[0]:
            raise PerceptionConfigError(f"CLIPSeg needs one query per frame, got {len(queries)} for {rgb.shape[0]}")
        for query in queries:
            if not isinstance(query, str) or not query.strip():
                raise PerceptionConfigError(f"CLIPSeg needs a non-empty text query, got {query!r}")
        batch, height, width = rgb.shape[:3]
        out = np.empty((batch, height, width), dtype=np.float32)
        if batch == 0:
            return out
        torch = self._torch
        conditions = torch.cat([self._query_embedding(q) for q in queries], dim=0)
        for start in range(0, batch, self.batch_size):
            stop = min(start + self.batch_size, batch)
            images = [rgb[i] for i in range(start, stop)]
            pixels = self.processor.image_processor(images=images, return_tensors="pt")["pixel_values"]
            with torch.no_grad():
                logits = self.model(
                    pixel_values=pixels.to(self.device),
                    conditional_embeddings=conditions[start:stop],
                ).logits
            # The model squeezes a batch of one to (h, w); restore the batch axis.
            logits = logits.reshape(stop - start, logits.shape[-2], logits.shape[-1])
            probs = torch.sigmoid(logits.float()).cpu().numpy()
            for i, prob in enumerate(probs):
                out[start + i] = cv2.resize(prob, (width, height), interpolation=cv2.INTER_LINEAR)
        np.clip(out, 0.0, 1.0, out=out)
        return out


def _byte_level_vocab() -> dict[str, int]:
    """GPT-2/CLIP byte-to-unicode alphabet, each symbol alone and word-final, plus specials."""
    printable = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(
        range(ord("®"), ord("ÿ") + 1)
    )
    codes = printable[:]
    extra = 0
    for byte in range(256):
        if byte not in printable:
            codes.append(256 + extra)
            extra += 1
    symbols = [chr(c) for c in codes]
    vocab: dict[str, int] = {}
    for symbol in symbols:
        vocab[symbol] = len(vocab)
    for symbol in symbols:
        vocab[symbol + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return vocab


def write_random_clipseg(directory: str | os.PathLike, *, size: str = "tiny", seed: int = 0) -> Path:
    """Save a randomly initialized CLIPSeg + processor to `directory` (for tests/benchmarks).

    size "tiny": 2-layer 32-wide text and vision towers on 32x32 inputs (~70K parameters).
    size "full": the default `CLIPSegConfig()` (ViT-B/16, ~150M parameters) with a 352x352
    processor like CIDAS/clipseg-rd64-refined. The tokenizer is byte-level with no merges.
    """
    import torch
    from transformers import (
        CLIPSegConfig,
        CLIPSegForImageSegmentation,
        CLIPSegProcessor,
        CLIPTokenizer,
        ViTImageProcessor,
    )

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    vocab = _byte_level_vocab()
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[])
    bos, eos = vocab["<|startoftext|>"], vocab["<|endoftext|>"]
    if size == "tiny":
        image_size = 32
        config = CLIPSegConfig(
            text_config=dict(
                vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                num_attention_heads=2, max_position_embeddings=64, bos_token_id=bos,
                eos_token_id=eos, pad_token_id=eos,
            ),
            vision_config=dict(
                hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                image_size=image_size, patch_size=8,
            ),
            projection_dim=16, reduce_dim=16, extract_layers=[0, 1],
            decoder_num_attention_heads=2, decoder_intermediate_size=32,
        )
    elif size == "full":
        image_size = 352
        config = CLIPSegConfig()
    else:
        raise PerceptionConfigError(f"random CLIPSeg size must be 'tiny' or 'full', got {size!r}")
    image_processor = ViTImageProcessor(
        size={"height": image_size, "width": image_size},
        image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225],
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = CLIPSegForImageSegmentation(config).eval()
    model.save_pretrained(str(directory))
    CLIPSegProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(str(directory))
    return directory
