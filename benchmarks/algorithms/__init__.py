"""Training algorithms: behaviour cloning (:mod:`.bc`), DAgger, PPO fine-tuning, MLP tuning."""
