"""sono_drake: robotic ultrasound navigation with an anatomical scene-graph world
model (after SonoGraph-WM), simulated in Drake."""

__version__ = "0.1.0"
