"""The learned world model: configuration, model, loss, training and checkpoints.

torch is imported only under this package (and planning/); nothing below it needs
torch.
"""
