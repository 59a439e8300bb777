"""Reverse diffusion in numpy (array-agnostic, so the torch reference runs the same code): noise
schedules, timesteps, the DDPM / DDIM / DPM-Solver++ samplers, the loop around an anchor with
classifier-free guidance, and the step-distillation targets."""
