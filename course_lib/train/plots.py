"""The plot of a finished run: train and validation loss, the best (kept) step and the stop."""

from __future__ import annotations

from course_lib.train.loop import TrainResult


def plot_losses(result: TrainResult):
    """Train and validation loss against steps, with the best (kept) step and the stop marked."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(7, 4))
    if result.train_losses:
        steps, losses = zip(*result.train_losses)
        axes.plot(steps, losses, alpha=0.5, label="train (action) loss")
    if result.val_losses:
        steps, losses = zip(*result.val_losses)
        axes.plot(steps, losses, "o-", label="validation loss")
    if result.best_step is not None:
        axes.axvline(result.best_step, color="green", linestyle="--",
                     label=f"best (kept) step {result.best_step}")
    if result.stop_reason == "early_stopping":
        axes.axvline(result.final_step, color="red", linestyle=":", label=f"early stop at {result.final_step}")
    axes.set(xlabel="step", ylabel="loss", yscale="log", title=f"Training ({result.stop_reason})")
    axes.legend()
    figure.tight_layout()
    return figure
