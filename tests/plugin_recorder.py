"""A test plug-in for `schedcp eval`: round-robin-like actions, and a record of what it was given."""

from __future__ import annotations

import numpy as np

CALLS: list[dict] = []  # one entry per instance: its options and every observation it saw


class Recorder:
    name = "recorder"

    def __init__(self, out: str, offset: int = 0, seed: int = -1):
        self.record = {"out": out, "offset": offset, "seed": seed, "obs": [], "actions": []}
        CALLS.append(self.record)

    def reset(self, env):
        self.n = env.n
        self.record["obs"] = []
        self.record["actions"] = []

    def act(self, obs, info):
        a = (np.arange(len(obs)) + info["t"] + self.offset_value()) % self.n
        self.record["obs"].append(obs.copy())
        self.record["actions"].append(a)
        return a

    def offset_value(self) -> int:
        return int(self.record["offset"])


class NoAct:
    name = "no_act"

    def reset(self, env):
        pass


class BadAct:
    name = "bad_act"

    def reset(self, env):
        pass

    def act(self, obs):
        return obs


class Nameless:
    name = 3

    def reset(self, env):
        pass

    def act(self, obs, info):
        return np.zeros(len(obs), int)


class Failing:
    name = "failing"

    def __init__(self, model: str = "missing.zip"):
        raise FileNotFoundError(f"no such file: {model}")

    def reset(self, env):
        pass

    def act(self, obs, info):
        return np.zeros(len(obs), int)


class Impostor(Recorder):
    """Takes a built-in's name: its results would be filed as Max Rate's."""

    name = "max_rate"

    def __init__(self, out: str = "x"):
        super().__init__(out)


class Injector(Impostor):
    """A name that would write a heading and a remote image into report.md."""

    name = "evil\n# heading ![](http://example.invalid/x.png)"


class Exiter:
    """Ends its process when it first acts, as a crashing extension or an out-of-memory kill would."""

    name = "exiter"

    def reset(self, env):
        pass

    def act(self, obs, info):
        import os

        os._exit(3)


class Threader:
    """Starts a thread that never ends (not a daemon) when it is reset: the process it runs in cannot exit alone."""

    name = "threader"

    def reset(self, env):
        import threading
        import time

        threading.Thread(target=lambda: time.sleep(3600), daemon=False).start()

    def act(self, obs, info):
        import numpy as np

        return np.zeros(obs.shape[0], dtype=np.int64)


class Forker(Threader):
    """Forks a child that outlives the evaluation by two minutes (holding whatever descriptors its process had)."""

    name = "forker"

    def reset(self, env):
        import os
        import time

        if os.fork() == 0:
            time.sleep(120)
            os._exit(0)
