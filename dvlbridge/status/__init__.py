"""The live status page: its model (sans-IO) and shipped assets."""
