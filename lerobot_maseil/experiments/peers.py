"""LeRobot's own policies as the experiments' peers, smaller than their defaults so that they train at the speed
of a 2-core CPU: the lerobot-train arguments of each (the experiment adds its data, steps and device flags).

Measured on this machine (kitchen benchmark, one thread, 2 runs at once): ACT at its defaults (40M parameters)
trains at 1.6 s/step, this one ~0.45; diffusion at its defaults infers at 1.7 s a step (100 denoising steps),
this one, with 10, trains at ~0.3 s/step.
"""

ACT_SMALL: tuple[str, ...] = (
    "--policy.type=act",
    "--policy.dim_model=256",
    "--policy.dim_feedforward=1024",
    "--policy.n_encoder_layers=2",
    "--policy.n_vae_encoder_layers=2",
    "--policy.chunk_size=50",
    "--policy.n_action_steps=50",
    "--policy.optimizer_lr=1e-4",
)
DIFFUSION_SMALL: tuple[str, ...] = (
    "--policy.type=diffusion",
    "--policy.down_dims=[64,128,256]",
    "--policy.num_inference_steps=10",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.scheduler_warmup_steps=50",
)
