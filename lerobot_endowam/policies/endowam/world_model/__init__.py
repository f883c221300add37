"""The EndoWAM world model (latent encoder + text embeddings + the video DiT); see README.md for
where the backbone comes from and what each module holds. Re-exports what `core` and `modeling_endowam` use.
"""

from .backbone import CosmosBackbone
from .encoders import BlockDCTEncoder, WanVAEEncoder
from .loading import add_lora, load_transformer, load_vae
from .model import Features, WorldModel
from .text import CosmosPromptEmbedder, HashedTextEmbedder

__all__ = [
    "BlockDCTEncoder",
    "CosmosBackbone",
    "CosmosPromptEmbedder",
    "Features",
    "HashedTextEmbedder",
    "WanVAEEncoder",
    "WorldModel",
    "add_lora",
    "load_transformer",
    "load_vae",
]
