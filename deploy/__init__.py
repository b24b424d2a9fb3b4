"""Deployment profiles and scripts, as package data (`hfmpc.common.resources.deploy_file`)."""
