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


def test_freed_training_memory_stays_in_the_process_only_inside_retained_heap():
    """In a fresh process: a heap that earlier tests left with large free chunks would serve the
    allocations below without faults whatever the setting."""
    script = textwrap.dedent("""
        import json, os, resource
        import torch
        from f3rm_drake import heap

        def faults_of_allocations():
            # minor page faults of allocating, writing and freeing a 64 MB tensor 8 times
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(8):
                torch.ones(16 * 2**20).sum()
            return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

        faults = {"glibc": heap._LIBC is not None, "outside": faults_of_allocations()}
        with heap.retained_heap():
            with heap.retained_heap():  # nested: the outer one's span
                pass
            faults["inside"] = faults_of_allocations()
        faults["after"] = faults_of_allocations()
        os.environ["F3RM_DRAKE_RETAIN_HEAP"] = "0"  # turned off (memory over speed)
        with heap.retained_heap():
            faults["turned_off"] = faults_of_allocations()
        print(json.dumps(faults))
    """)
    import json
    import resource

    import pytest

    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    faults = json.loads(proc.stdout.strip().splitlines()[-1])
    if not faults["glibc"]:
        pytest.skip("not glibc: retained_heap is a no-op")
    pages = 64 * 2**20 // resource.getpagesize()
    assert faults["outside"] > 6 * pages, faults  # unmapped when freed: every allocation faults its pages in
    # the pages are reused: 1 to 3 of the 8 allocations fault them in on this VM (the heap's growth, and
    # the host reclaiming idle pages), against all 8 outside
    assert faults["inside"] < faults["outside"] / 2, faults
    assert faults["after"] > 6 * pages, faults  # glibc's defaults again
    assert faults["turned_off"] > 6 * pages, faults
