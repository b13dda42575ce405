"""The replay's prediction worker processes: the records' battery forward model in ``jobs - 1``
processes (``powersvc replay --jobs``) while the reader goes on with the log.

``PredictionWorkers(n)`` starts them (forkserver) and returns the results in submission order;
``prediction_worker`` is the loop each process runs (PredictionJobs in, finished Predictions out).
"""
from __future__ import annotations

import logging
import threading
from collections import deque

from powersvc.prediction import predictor as pred

__all__ = ["MAX_JOBS_UNANSWERED", "PredictionWorkerError", "PredictionWorkers", "prediction_worker"]

log = logging.getLogger(__name__)

#: Jobs sent to the workers and not yet answered. Bounded so that neither pipe can fill (a job is
#: ~2 KB, a finished record ~1 KB; a pipe holds 64 KB): the reader and a worker never both wait on a
#: full pipe.
MAX_JOBS_UNANSWERED = 24


class PredictionWorkerError(RuntimeError):
    """A replay's prediction worker could not start or failed on a job."""


def prediction_worker(requests, results) -> None:
    """Worker process: PredictionJobs in, finished Predictions out, in order (one warm start per vehicle)."""
    warm: dict[str, pred.WarmStart] = {}
    while True:
        try:
            job = requests.recv()
        except EOFError:
            return
        if job is None:
            return
        try:
            w = warm.get(job.vehicle)
            if w is None:
                w = warm[job.vehicle] = pred.WarmStart()
            out = (True, job.finish(job.run(w)))
        except Exception as exc:  # reported to the reader, which raises it: the worker must not die silently
            out = (False, f"{type(exc).__name__}: {exc}")
        results.send(out)


class PredictionWorkers:
    """Worker processes for the records' battery forward model, fed over pipes; results come back in
    submission order. forkserver, not fork: the replay may hold threads (Zenoh, the progress bar)
    that a forked child must not inherit; the server preloads the engine (numpy, scipy, filterpy),
    and the processes start from a thread while this process reads the log."""

    def __init__(self, n: int, *, fallback: bool = False) -> None:
        import multiprocessing

        #: When the workers cannot start: compute the jobs here instead of failing (auto --jobs).
        self._fallback = fallback
        self._local_warm: dict[str, pred.WarmStart] = {}

        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["powersvc.engine", "powersvc.replay_workers"])
        self._req, self._res, self._procs = [], [], []
        for _ in range(n):
            req_r, req_w = ctx.Pipe(duplex=False)
            res_r, res_w = ctx.Pipe(duplex=False)
            self._req.append(req_w)
            self._res.append(res_r)
            self._procs.append(ctx.Process(target=prediction_worker, args=(req_r, res_w), daemon=True,
                                           name="powersvc-prediction"))
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        threading.Thread(target=self._start, name="prediction-workers-start", daemon=True).start()
        self._next = 0
        self._backlog: deque = deque()  # (worker, job) not sent yet, oldest first
        self._unanswered = 0

    def _start(self) -> None:
        try:
            for p in self._procs:
                p.start()
        except (OSError, RuntimeError) as exc:  # reported by the next submit/result, not lost in this thread
            self._start_error = exc
            if self._fallback:
                log.warning("replay: prediction workers did not start (%s); predicting in this process", exc)
        finally:
            self._started.set()

    def _check_started(self) -> None:
        if self._start_error is not None and not self._fallback:
            raise PredictionWorkerError(f"prediction workers did not start: {self._start_error}") from self._start_error

    @property
    def _local(self) -> bool:
        """Workers failed to start and the jobs run in this process (fallback)."""
        return self._start_error is not None and self._fallback

    def submit(self, job) -> int:
        """Queue a job (sent when a worker can take it); returns the index of the worker whose
        result pipe will carry its result. Results must be collected in submission order."""
        k = self._next % len(self._req)
        self._next += 1
        self._backlog.append((k, job))
        self._flush()
        return k

    def _flush(self) -> None:
        if not self._started.is_set():
            return
        self._check_started()
        if self._local:
            return
        while self._backlog and self._unanswered < MAX_JOBS_UNANSWERED:
            k, job = self._backlog[0]
            try:
                self._req[k].send(job)
            except OSError as exc:  # the worker is gone (broken pipe)
                if not self._fallback:
                    raise PredictionWorkerError(f"a prediction worker process is gone: {exc}") from exc
                log.warning("replay: a prediction worker is gone (%s); predicting in this process", exc)
                self._start_error = exc
                return
            self._backlog.popleft()
            self._unanswered += 1

    def ready(self, k: int) -> bool:
        """Whether the oldest uncollected job's result (on worker ``k``) can be read without waiting."""
        self._flush()
        return True if self._local else self._res[k].poll()

    def result(self, k: int, job):
        """The oldest uncollected job's result (waits for it); ``job`` is that job (computed here
        if the workers are gone and ``fallback`` is on)."""
        if self._backlog and not self._unanswered:
            self._started.wait()
            self._flush()
        if self._local:
            if self._backlog and self._backlog[0][1] is job:
                self._backlog.popleft()
            w = self._local_warm.setdefault(job.vehicle, pred.WarmStart())
            return job.finish(job.run(w))
        try:
            ok, value = self._res[k].recv()
        except EOFError:
            if not self._fallback:
                raise PredictionWorkerError("a prediction worker process exited") from None
            log.warning("replay: a prediction worker exited; predicting in this process")
            self._start_error = PredictionWorkerError("a prediction worker process exited")
            self._backlog.clear()  # every job still waiting is computed here from the reader's queue
            return self.result(k, job)
        self._unanswered -= 1
        if not ok:
            raise PredictionWorkerError(f"prediction worker failed: {value}")
        return value

    def close(self) -> None:
        self._started.wait()
        for c in self._req:
            try:
                c.send(None)
            except OSError:
                pass  # the worker is gone already (or never started)
        for p in self._procs:
            if p.pid is not None:
                p.join(5.0)
                if p.is_alive():
                    p.terminate()
                    p.join(1.0)
        for c in self._req + self._res:
            c.close()
