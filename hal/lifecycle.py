"""`with thing:` opens it (if it has anything to open) and closes it on the way out.

One definition of that protocol for everything the HAL and its simulators hand out (devices,
the CAN link, the simulated rig and goniometer), so that each of them only says what opening
and closing mean for it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from types import TracebackType
from typing import Self


class Closeable(ABC):
    def open(self) -> None:
        """Nothing to open by default: the constructor did it."""
        return None

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
