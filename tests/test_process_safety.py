"""A process that renders with Drake's VTK and then trains with torch must not crash.

On GPU-less machines VTK renders through Mesa's LLVM; a later first import of
``torch._dynamo`` (triton) segfaulted the process (it crashed ``make demo``).
Run in a subprocess, since the failure mode is a segfault.

Also: the training loops' process-wide allocator setting (``heap.retained_heap``) holds only inside them.
"""

import subprocess
import sys
import textwrap

import pytest


@pytest.mark.slow
def test_render_then_optimiser_and_grasping_import_in_one_process(tmp_path):
    script = textwrap.dedent(f"""
        from f3rm_drake.systems.scene_settle import generate_settled_scene
        from f3rm_drake.systems.scan import run_scan
        scene = generate_settled_scene("mug_lip", seed=0, num_distractors=0, out_dir={str(tmp_path / "scene")!r})
        run_scan(scene, {str(tmp_path / "scan")!r}, views=2, width=64, height=36, progress=False)
        import torch
        import f3rm_drake.grasping, f3rm_drake.fields
        torch.optim.Adam([torch.zeros(3, requires_grad=True)]).step()
        print("survived")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-2000:]}"
    assert "survived" in proc.stdout


def test_freed_training_memory_stays_in_the_process_inside_retained_heap():
    """In a fresh process (a heap that earlier tests left with large free chunks would serve the
    allocations without faults whatever the setting): freed pages are reused inside the span."""
    script = textwrap.dedent("""
        import json, resource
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
            faults["inside"] = faults_of_allocations()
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


def test_retained_heap_sets_glibc_for_the_outermost_span_only_and_restores_it(monkeypatch):
    """The allocator settings, through a stand-in libc: page-fault counts after the span varied on
    this VM (once 3 of 8 allocations faulted with glibc's defaults back), the calls do not."""
    from f3rm_drake import heap

    calls = []

    class FakeLibc:
        def mallopt(self, param, value):
            calls.append(("mallopt", param, value))

        def malloc_trim(self, pad):
            calls.append(("malloc_trim", pad))

    monkeypatch.setattr(heap, "_LIBC", FakeLibc())
    monkeypatch.delenv("F3RM_DRAKE_RETAIN_HEAP", raising=False)
    with heap.retained_heap():
        with heap.retained_heap():  # nested: the outer one's span
            pass
        assert calls == [("mallopt", heap._M_MMAP_MAX, 0), ("mallopt", heap._M_TRIM_THRESHOLD, 2**31 - 1)]
    assert calls[2:] == [("mallopt", heap._M_MMAP_MAX, 65536), ("mallopt", heap._M_TRIM_THRESHOLD, 128 * 1024),
                         ("malloc_trim", 0)]  # glibc's defaults again, the free memory given back
    calls.clear()
    monkeypatch.setenv("F3RM_DRAKE_RETAIN_HEAP", "0")  # turned off (memory over speed)
    with heap.retained_heap():
        pass
    assert calls == []
