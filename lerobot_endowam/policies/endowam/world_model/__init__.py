"""The EndoWAM world model (latent encoder + text embeddings + the video DiT); see README.md."""

from .model import (
    BlockDCTEncoder,
    CosmosBackbone,
    CosmosPromptEmbedder,
    Features,
    HashedTextEmbedder,
    WanVAEEncoder,
    WorldModel,
    add_lora,
    load_transformer,
    load_vae,
    sinusoid,
)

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
    "sinusoid",
]
