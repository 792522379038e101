"""Shipped data: the published Droplet models and the emulator's world profiles."""
