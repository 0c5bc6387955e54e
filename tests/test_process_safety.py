"""A process that renders with Drake's VTK and then trains with torch must not crash.

On GPU-less machines VTK renders through Mesa's LLVM; a later first import of
``torch._dynamo`` (triton) segfaulted the process (it crashed ``make demo``).
Run in a subprocess, since the failure mode is a segfault.

Also: the training loops' process-wide allocator setting (``heap.retained_heap``) holds only inside them.
"""

import subprocess
import sys
import textwrap


def test_render_then_optimiser_and_grasping_import_in_one_process(tmp_path):
    script = textwrap.dedent(f"""
        from f3rm_drake.scenes import generate_scene
        from f3rm_drake.systems.scan import run_scan
        scene = generate_scene("mug_lip", seed=0, num_distractors=0, out_dir={str(tmp_path / "scene")!r})
        run_scan(scene, {str(tmp_path / "scan")!r}, views=2, width=64, height=36, progress=False)
        import torch
        import f3rm_drake.grasping, f3rm_drake.fields
        torch.optim.Adam([torch.zeros(3, requires_grad=True)]).step()
        print("survived")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-2000:]}"
    assert "survived" in proc.stdout


def test_freed_training_memory_stays_in_the_process_only_inside_retained_heap(monkeypatch):
    import resource

    import pytest
    import torch

    from f3rm_drake import heap

    if heap._LIBC is None:
        pytest.skip("not glibc: retained_heap is a no-op")

    def faults_of_allocations() -> int:
        """Minor page faults of allocating, writing and freeing a 64 MB tensor 8 times."""
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(8):
            torch.ones(16 * 2**20).sum()
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    pages = 64 * 2**20 // resource.getpagesize()
    assert faults_of_allocations() > 6 * pages  # unmapped when freed: every allocation faults its pages in
    with heap.retained_heap():
        with heap.retained_heap():  # nested: the outer one's span
            pass
        assert faults_of_allocations() < 2 * pages  # the first allocation's pages are reused
    assert faults_of_allocations() > 6 * pages  # glibc's defaults again
    monkeypatch.setenv("F3RM_DRAKE_RETAIN_HEAP", "0")  # turned off (memory over speed)
    with heap.retained_heap():
        assert faults_of_allocations() > 6 * pages
