"""Cooperative locomotion of three-sphere swimmers: kernel binding, environments, training."""
