"""Flax NNX backbones (Qwen2, SigLIP, DINOv2) and their Hugging Face safetensors loaders."""
