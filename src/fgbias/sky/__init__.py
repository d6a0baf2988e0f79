"""The sky: CMB, foreground templates and emission models, masks, and the simulator."""
