"""The live controller process: Zenoh subscriptions, an inference thread, commands and telemetry."""
