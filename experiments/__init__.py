"""Command-line jobs (one module each: python -m experiments.<job>) and their ml_collections configs."""


def quiet_logs() -> None:
    """The jobs' logging unless --verbosity was given: absl at WARNING (orbax logs every checkpoint save at
    INFO) and coil_jax's own loggers at INFO (the trainer's start-up phases, e.g. "start-up: first_step took",
    which scripts/device_pipeline.sh waits for, and its steps without a progress bar)."""
    import logging as std_logging

    from absl import flags, logging

    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)
        std_logging.getLogger("coil_jax").setLevel(std_logging.INFO)
