"""The quickstart notebook runs headless, top to bottom, without errors; its learning loop takes the fast path."""
import os

import nbformat
from nbclient import NotebookClient

from torchconic import cpu_kernel

NOTEBOOK = os.path.join(os.path.dirname(__file__), "..", "notebooks", "quickstart.ipynb")


def test_quickstart_notebook_runs(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 6  # renders, fit, overlay, plots
    text = "".join(o.get("text", "") for o in outputs)
    assert "max joint error" in text and "render loss" in text and "frames/s" in text
    # The learning loop's backward: the C kernel's wherever this process has it (the notebook's
    # kernel inherits TORCHCONIC_CPU_KERNEL and the compiler), else the torch reference.
    fast = cpu_kernel.available()
    assert f"the renderer's backward is {'_KernelRenderBackward' if fast else '_AnalyticRenderBackward'}" in text
