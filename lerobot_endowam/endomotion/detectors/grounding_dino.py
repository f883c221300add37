"""Grounding DINO (transformers' zero-shot object detection) prompted with the instruction's target.

The model and its processor load with `AutoProcessor` and `AutoModelForZeroShotObjectDetection`
from a local folder or a Hub id the user names (`model`); nothing else is fetched, and with
HF_HUB_OFFLINE set only a local folder or the Hub cache is read. Per frame the highest-scoring box
above `box_threshold` (whose phrase also passes `text_threshold`) is the target; the lumen comes
from the pixel lumen detector (pixel.py): an endoscope video has no depth map, and an open-vocabulary
detector has no word for "the dark opening ahead".

The prompt is the instruction itself unless `prompt` is given ("{instruction}" in it is filled in):
Grounding DINO grounds the noun phrases of a sentence, and the instruction names its target.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..detect import Detection, FrameDetections
from . import EpisodeView
from .pixel import LumenPixelDetector

BATCH = 8  # frames per forward pass
HOW_TO_GET_WEIGHTS = (
    "download the weights once with `huggingface-cli download IDEA-Research/grounding-dino-tiny "
    "--local-dir DIR` (or your fine-tuned checkpoint) and pass --detector-model DIR"
)


def _looks_like_path(model: str) -> bool:
    return model.startswith((".", "/", "~")) or model.count("/") != 1 or Path(model).exists()


def load(model: str, device: str = "cpu"):
    """(processor, model) of a local folder or Hub id; a clear ValueError when neither is there."""
    from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

    path = Path(model).expanduser()
    if _looks_like_path(model) and not path.is_dir():
        raise ValueError(f"--detector-model {model}: no such folder; {HOW_TO_GET_WEIGHTS}")
    source = str(path) if path.is_dir() else model
    try:
        processor = AutoProcessor.from_pretrained(source)
        net = AutoModelForZeroShotObjectDetection.from_pretrained(source)
    except (OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"--detector-model {model} is neither a local Grounding DINO folder nor reachable on the Hub "
            f"({first}); {HOW_TO_GET_WEIGHTS}"
        ) from None
    return processor, net.to(device).eval()


def _digest(model: str) -> str | None:
    """The weights' digest of a local folder (None for a Hub id: its name is its identity)."""
    from ..fingerprint import file_digest

    path = Path(model).expanduser()
    files = sorted(path.glob("*.safetensors")) + sorted(path.glob("*.bin")) if path.is_dir() else []
    return ",".join(file_digest(f) for f in files) or None


class GroundingDinoDetector:
    """Target boxes from Grounding DINO, lumen boxes from the pixel lumen detector."""

    name = "grounding-dino"
    needs_renders = False

    def __init__(
        self,
        model: str | None = None,
        box_threshold: float = 0.35,
        text_threshold: float = 0.25,
        prompt: str | None = None,
        device: str = "cpu",
        batch: int = BATCH,
    ):
        if not model:
            raise ValueError(f"the grounding-dino detector needs --detector-model; {HOW_TO_GET_WEIGHTS}")
        for name, v in (("box_threshold", box_threshold), ("text_threshold", text_threshold)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {v}")
        self.model, self.box_threshold, self.text_threshold = model, box_threshold, text_threshold
        self.prompt, self.device, self.batch = prompt, device, batch
        self.processor, self.net = load(model, device)
        self.lumen = LumenPixelDetector(detect_target=False)

    def plan(self) -> dict:
        return {
            "name": self.name,
            "model": self.model if _digest(self.model) is None else Path(self.model).name,
            "weights": _digest(self.model),
            "box_threshold": self.box_threshold,
            "text_threshold": self.text_threshold,
            "prompt": self.prompt,
            "lumen": self.lumen.plan(),
        }

    def text(self, instruction: str) -> str:
        """The prompt of an instruction (Grounding DINO wants lower case ending in '.')."""
        text = (self.prompt or "{instruction}").format(instruction=instruction).strip().lower()
        return text if text.endswith(".") else text + "."

    def targets(self, frames: np.ndarray, instruction: str) -> list[Detection | None]:
        """The best box per frame (None below the thresholds), as a schema OBB (axis-aligned)."""
        import torch

        n = frames.shape[1]
        text = self.text(instruction)
        out: list[Detection | None] = []
        for i in range(0, len(frames), self.batch):
            images = list(frames[i : i + self.batch])
            inputs = self.processor(images=images, text=[text] * len(images), return_tensors="pt")
            inputs = inputs.to(self.device)
            with torch.inference_mode():
                raw = self.net(**inputs)
            results = self.processor.post_process_grounded_object_detection(
                raw,
                inputs["input_ids"],
                threshold=self.box_threshold,
                text_threshold=self.text_threshold,
                target_sizes=[(n, n)] * len(images),
            )
            for r in results:
                if len(r["scores"]) == 0:
                    out.append(None)
                    continue
                k = int(torch.argmax(r["scores"]))
                x0, y0, x1, y1 = (float(v) / n for v in r["boxes"][k].clamp(0, n))
                box = np.array([(x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, 1 / n), max(y1 - y0, 1 / n), 0.0])
                out.append(Detection(box, 0.0, int(round((x1 - x0) * (y1 - y0) * n * n))))
        return out

    def detect(self, view: EpisodeView, branch: bool) -> list[FrameDetections]:
        lumens, _ = self.lumen.boxes(view.frames)
        targets = self.targets(view.frames, view.instruction)
        return [FrameDetections(t, lu) for t, lu in zip(targets, lumens, strict=True)]


# A vocabulary for the random-weights models below: enough for the env's instructions.
_WORDS = [
    "[PAD]",
    "[UNK]",
    "[CLS]",
    "[SEP]",
    "[MASK]",
    ".",
    ",",
    "a",
    "an",
    "the",
    "to",
    "of",
    "in",
    "on",
    "and",
    "into",
    "up",
    "down",
    "around",
    "kidney",
    "stone",
    "calyx",
    "upper",
    "middle",
    "lower",
    "lesion",
    "papilla",
    "esophagus",
    "esophageal",
    "sphincter",
    "duodenum",
    "pylorus",
    "flexure",
    "ureter",
    "renal",
    "pelvis",
    "ureteroscope",
    "navigate",
    "reach",
    "centre",
    "pass",
    "advance",
    "follow",
]


def save_random_model(folder: Path, size: str = "test", image_side: int = 128) -> Path:
    """A Grounding DINO with random weights and its processor saved to `folder` (nothing downloaded).

    size "test": a few layers of a few channels, for tests; "tiny": Grounding DINO tiny's
    configuration (Swin-T, a BERT-base text encoder, 900 queries: the real model's cost) with the
    processor's own resize (shortest edge 800). The vocabulary is a small one: the text encoder's
    cost depends on the prompt's length, not on the vocabulary's.
    """
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        SwinConfig,
    )

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.txt").write_text("\n".join(_WORDS) + "\n")
    tokenizer = BertTokenizerFast(vocab_file=str(folder / "vocab.txt"))
    if size == "tiny":
        config = GroundingDinoConfig()
        image_processor = GroundingDinoImageProcessor()
    elif size == "test":
        config = GroundingDinoConfig(
            backbone_config=SwinConfig(
                embed_dim=8,
                depths=[1, 1, 1, 1],
                num_heads=[1, 1, 1, 1],
                window_size=4,
                image_size=image_side,
                out_features=["stage2", "stage3", "stage4"],
            ),
            text_config=BertConfig(
                vocab_size=len(_WORDS),
                hidden_size=32,
                num_hidden_layers=1,
                num_attention_heads=2,
                intermediate_size=32,
                max_position_embeddings=64,
            ),
            d_model=32,
            encoder_layers=1,
            decoder_layers=2,
            encoder_attention_heads=2,
            decoder_attention_heads=2,
            encoder_ffn_dim=32,
            decoder_ffn_dim=32,
            num_queries=10,
            max_text_len=48,
            num_feature_levels=3,
            encoder_n_points=2,
            decoder_n_points=2,
            text_enhancer_ffn_dim=32,
            fusion_ffn_dim=32,
        )
        image_processor = GroundingDinoImageProcessor(
            size={"shortest_edge": image_side, "longest_edge": image_side}
        )
    else:
        raise ValueError(f"size must be 'test' or 'tiny', got {size!r}")
    import torch

    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = GroundingDinoForObjectDetection(config).eval()
    model.save_pretrained(folder)
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(folder)
    return folder
