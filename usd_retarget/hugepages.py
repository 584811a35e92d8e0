"""NumPy's transparent-huge-page hint: left as NumPy sets it (this module keeps the record).

On Linux, NumPy asks the kernel for transparent huge pages for every array of 4 MB or more
(madvise(MADV_HUGEPAGE)); with /sys/kernel/mm/transparent_hugepage/defrag = madvise the first
touch of such an array can stall in direct memory compaction when free memory is fragmented.
The tool used to turn the hint off inside reading.read_animation and articulated.solve through
NumPy's private `_set_madvise_hugepage`, after runs that read 134 782 × 480 in 12.5 s with the
hint and 1.1 s without, and solved 480 articulated frames in 45.6 s against 26.3 s.

It no longer does: a library call must not change its host's NumPy, NumPy's only public switch
(NUMPY_MADVISE_HUGEPAGE, read once at NumPy's import) is process-wide, which would also take the
hint from the COM model's long passes that ran faster with it, and alternating runs on the same
machine (defrag = madvise, no compaction stalls: /proc/vmstat compact_stall 0) found no gain:

* read_animation at 134 782 × 480, fresh processes: 0.55–0.61 s without the hint, 0.58–0.87 s
  with it (the first of each pair 1.45 s, a cold page cache);
* `run --model articulated` at 33 705 × 240: optimise 29.4 / 30.0 s with the hint, 29.9 / 30.7 s
  without (whole run 58.9 / 59.0 s against 58.9 / 61.3 s).

The earlier stalls need fragmented memory, or were partly the virtual machine's first-touch cost
(README, "Long and dense shots"). Where they show, NUMPY_MADVISE_HUGEPAGE=0 in the environment
turns the hint off for the whole process, NumPy's own documented way ("Global state").
"""

__all__: list[str] = []
