"""The applications' output helpers moved to ``fingerik_torch.output``; this name is kept for old imports."""

from ..output import (
    OutputError,
    OutputFiles,
    discarded_note,
    output_files,
    prepare_output_dir,
    save_figure,
    write_atomic,
    write_json,
    write_text,
)

__all__ = [
    "OutputError",
    "OutputFiles",
    "discarded_note",
    "output_files",
    "prepare_output_dir",
    "save_figure",
    "write_atomic",
    "write_json",
    "write_text",
]
