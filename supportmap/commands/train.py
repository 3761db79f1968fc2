"""`supportmap train`: fit the structure-class and support classifiers on generated scenes (deterministic)."""

from __future__ import annotations

from pathlib import Path

import typer

# the training functions' former home: importers of supportmap.commands.train keep working
from supportmap.inference.training import find_scenes, segmented_samples, train_models  # noqa: F401


def add_commands(app: typer.Typer) -> None:
    @app.command()
    def train(
        data: Path = typer.Option(..., "--data", help="Folder of generated scenes (native folders with labels/)."),
        out: Path = typer.Option(Path("inference/models"), "--out", help="Where the .npz models are written."),
        seed: int = typer.Option(0, "--seed", help="Seed of every random choice in training."),
        segmented: bool = typer.Option(True, "--segmented/--ground-truth-only",
                                       help="Also train on the regions segment_view finds."),
        merge: bool = typer.Option(True, "--merge/--no-merge", help="Also train the segmentation merge model."),
    ) -> None:
        """Train the structure-class and support classifiers on generated scenes."""
        from supportmap.datasets.atomic import MODELS, check_output

        check_output(out, MODELS, inputs=[data])
        for name, path in train_models(data, out, seed, segmentation=merge, segmented=segmented).items():
            typer.echo(f"{name}: {path}")
