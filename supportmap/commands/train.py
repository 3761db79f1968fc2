"""`supportmap train`: fit the structure-class and support classifiers on generated scenes (deterministic)."""

from __future__ import annotations

from pathlib import Path

import typer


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
        from supportmap.inference.training import train_models

        check_output(out, MODELS, inputs=[data])
        for name, path in train_models(data, out, seed, segmentation=merge, segmented=segmented).items():
            typer.echo(f"{name}: {path}")
