"""Shipped scenes, as package data (`hfmpc.common.resources.shipped_scene`)."""
