"""Every performance threshold of the data path, named once: what it switches, why, and the
benchmark that measures it.

None of these changes what a round computes (the weights are bit-identical either side of
each threshold; tests/test_transport.py and tests/test_core_faults.py run models on both
sides); they change where and how the work runs. The figures behind each value live in
docs/benchmarks.md under the benchmark named here, with the command that reproduces them,
and their history in git, not in the code.
"""

from __future__ import annotations

# ----------------------------------------------------------------------------- server core

#: Models below this many bytes have a round's numeric work (a push's check and fold, the
#: merge and the optimizer step) done on the event loop; larger ones in a thread so that
#: health checks and metrics stay answered. Below it a thread hop per push costs more than
#: it frees. Two behaviours follow from it: a push folded on the loop cannot be cancelled
#: midway, so it waits for the release and is answered with the others; and pushes already
#: in can fold together in one pass. Measured by bench/bench_round.py (inline against a hop
#: per push at the paper's large network).
INLINE_BYTES: int = 1 << 22

#: Pushes below this many bytes have their norm measured by their check (one sum of squares
#: that also validates them, on bytes that come cold from the worker); larger ones by their
#: fold (squares of each block while it is in the cache, after a plain-sum check that runs
#: on every core). Measured by bench/prof_push.py.
NORM_IN_CHECK_BYTES: int = 1 << 22

#: Optimizer steps of models below this many bytes run torch on one thread: on a shared host
#: the other core is busy with workers and torch's two-thread team waits for it. Measured by
#: bench/bench_round.py.
ONE_THREAD_STEP_BYTES: int = 1 << 22

#: Elements per block of the server's blocked loops (sums.py): a float64 block stays in the
#: L2 cache. Measured by bench/bench_server.py (fold throughput).
BLOCK: int = 1 << 16

#: Arrays of at least this many elements are split across threads (copies, sums); smaller
#: ones are faster in one call than the hand-off costs. Measured by bench/bench_server.py.
PARALLEL_MIN: int = 1 << 21

#: Pulls that stream data at the same time; the others wait after their header, which bounds
#: the server's memory in the number of workers (each streaming pull holds its current chunk
#: twice). Measured by bench/bench_server.py (memory against workers).
PULL_STREAMS: int = 4

# ----------------------------------------------------------------------------- transports

#: Default size of a data chunk on the gRPC streams: streaming in chunks of a few MiB is
#: several times faster than one message with a bytes field. Measured by bench/bench_server.py.
DEFAULT_CHUNK_BYTES: int = 2 * 1024 * 1024

#: Payloads up to this size travel inside their header on a session (one message, not two).
#: Measured by bench/bench_round.py.
INLINE_PAYLOAD_BYTES: int = 1 << 20

#: The server's per-stream HTTP/2 receive window: what a push that waits for a staging buffer
#: can park in the server. Measured by bench/bench_server.py --only sweep.
SERVER_STREAM_WINDOW: int = 64 * 1024

#: A client's per-stream HTTP/2 receive window: one stream per worker, so it costs the worker
#: 4 MiB at most and lets pulls stream without waiting on window updates.
CLIENT_STREAM_WINDOW: int = 4 * 1024 * 1024

#: Upper bound of a gRPC connection's preallocated TCP read buffer (both sides); without it
#: every connection that once streamed a model keeps megabytes. Measured by
#: bench/bench_server.py --only sweep.
READ_BUFFER_BYTES: int = 256 * 1024

#: What the server's socket sessions read ahead of the frame they are parsing (then the
#: socket's reading pauses): one gRPC read buffer's worth.
SERVER_READ_AHEAD: int = READ_BUFFER_BYTES

#: Frames up to about this size are parsed out of a socket session's shared read buffer;
#: larger ones get a buffer of their own.
SCRATCH_BYTES: int = 64 * 1024

#: What a client's socket session reads ahead of the frame it asks for, at most (one buffer
#: per session).
CLIENT_READ_AHEAD: int = 1 << 16
