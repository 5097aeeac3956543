"""A stand-in bus session for gateway app tests (shared by the test modules that build the app)."""

from __future__ import annotations


class _Token:
    def undeclare(self) -> None:
        pass


class _Liveliness:
    def declare_token(self, _key: object) -> _Token:
        return _Token()


class Session:
    """Just enough of a zenoh session for the app's lifespan (a liveliness token)."""

    def liveliness(self) -> _Liveliness:
        return _Liveliness()
