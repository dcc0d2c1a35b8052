"""Examples of the plugin: run them from the repository root (`python -m examples.metaworld_main`)."""
