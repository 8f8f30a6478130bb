"""A deterministic in-memory CAN bus for one thread: frames delivered in send order.

:class:`OrderedBus` is the medium, :meth:`OrderedBus.member` a python-can bus on it. A frame
sent by a member goes into one queue; the queue is delivered frame by frame, each frame to
every other member whose filters accept it (in the order the members joined) before the next
frame. A member is either a FIFO (read with ``recv``, as a plant or a gateway reads its bus) or
a callback called at delivery (an MCU's RX interrupt); a frame a callback sends goes to the end
of the queue, so every member sees one global order and the whole exchange finishes inside the
``send`` that started it. Nothing waits and nothing depends on the clock.

In one thread nothing can arrive later: a member made with ``starve`` raises that exception
when ``recv`` with a timeout finds its FIFO empty (the lockstep barrier would otherwise wait out
its timeout for a frame no one will send); ``recv(timeout=0)`` returns None.

Routing: which members take a frame depends only on its ID and ID format, so the medium keeps,
per ``(arbitration ID, extended)``, the accepting members in join order (:meth:`OrderedBus.route`,
the filter rule of :meth:`OrderedBus.route_reference` evaluated once per ID), and forgets them
whenever a member joins, leaves or changes its filters.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import can
import can.typechecking

__all__ = ["OrderedBus", "OrderedMember"]


class OrderedBus:
    """The medium: members, and the queue of frames not yet delivered."""

    def __init__(self) -> None:
        self.members: list[OrderedMember] = []
        self._queue: deque[tuple[can.Message, OrderedMember]] = deque()
        self._delivering = False
        #: (arbitration ID, extended) → the members that accept it, in join order
        self._routes: dict[tuple[int, bool], tuple[OrderedMember, ...]] = {}
        #: frames sent so far
        self.frames = 0

    def member(self, on_frame: Callable[[can.Message], object] | None = None, *,
               starve: Callable[[], Exception] | None = None) -> OrderedMember:
        """A new member: a FIFO (``on_frame`` None) or a delivery callback.

        :param starve: builds the exception ``recv`` raises when it would have to wait.
        """
        m = OrderedMember(self, on_frame, starve)
        self.members.append(m)
        self.forget_routes()
        return m

    def forget_routes(self) -> None:
        """Drop the routing table (a member joined, left or changed its filters). Cleared in
        place, not replaced: a delivery loop running holds the table; a member that leaves
        during a delivery still gets the frame being delivered, as when it was sent."""
        self._routes.clear()

    def route_reference(self, aid: int, extended: bool) -> tuple[OrderedMember, ...]:
        """The members whose filters accept a frame with this ID, in join order, evaluated
        filter by filter (python-can's rule, see :meth:`OrderedMember._apply_filters`)."""
        return tuple(
            member for member in self.members
            if member.accepts is None or any(aid & mask == cid and (e is None or e == extended)
                                             for cid, mask, e in member.accepts))

    def route(self, aid: int, extended: bool) -> tuple[OrderedMember, ...]:
        """:meth:`route_reference`, computed once per ``(aid, extended)`` and kept."""
        key = (aid, bool(extended))
        members = self._routes.get(key)
        if members is None:
            members = self._routes[key] = self.route_reference(aid, key[1])
        return members

    def _send(self, msg: can.Message, sender: OrderedMember) -> None:
        self.frames += 1
        self._queue.append((msg, sender))
        if self._delivering:
            return  # sent from a callback: delivered by the loop below, in order
        self._delivering = True
        try:
            queue, routes, route = self._queue, self._routes, self.route
            while queue:
                m, src = queue.popleft()
                members = routes.get((m.arbitration_id, m.is_extended_id))
                if members is None:
                    members = route(m.arbitration_id, m.is_extended_id)
                for member in members:
                    if member is src:
                        continue
                    # OrderedMember.deliver, inlined (one call less per frame and receiver)
                    on_frame = member.on_frame
                    if on_frame is not None:
                        on_frame(m)
                    else:
                        member._fifo.append(m)
        finally:
            self._delivering = False
            self._queue.clear()  # a callback raised: what it left is not delivered


class OrderedMember(can.BusABC):
    """One member of an :class:`OrderedBus` (made by :meth:`OrderedBus.member`).

    Filters are applied at delivery (``set_filters`` as on any python-can bus, compiled by
    :meth:`_apply_filters`).
    """

    def __init__(self, medium: OrderedBus, on_frame: Callable[[can.Message], object] | None,
                 starve: Callable[[], Exception] | None) -> None:
        self.medium = medium
        #: the delivery callback; None: frames go to the FIFO :meth:`recv` reads
        self.on_frame = on_frame
        self._starve = starve
        self._fifo: deque[can.Message] = deque()
        #: the filters as (id & mask, mask, extended or None); None: every frame
        self.accepts: tuple[tuple[int, int, bool | None], ...] | None = None
        super().__init__(channel="ordered")
        self.channel_info = "in-process ordered bus"

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Compile ``filters`` for delivery (python-can's rule: a frame passes when any filter
        matches ``id & mask``, and its ``extended`` flag when the filter has one)."""
        self.medium.forget_routes()
        if not filters:
            self.accepts = None
            return
        self.accepts = tuple(
            (f["can_id"] & f["can_mask"], f["can_mask"],
             bool(f["extended"]) if "extended" in f else None)
            for f in filters)

    def deliver(self, msg: can.Message) -> None:
        """Take one frame from the medium (the filters already passed; the medium's delivery
        loop does the same inline)."""
        if self.on_frame is not None:
            self.on_frame(msg)
        else:
            self._fifo.append(msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue ``msg`` on the medium; it is delivered before this returns (unless sent from
        a delivery callback, when the delivery already running takes it)."""
        self.medium._send(msg, self)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame of the FIFO; when empty: None, or the ``starve`` exception if a wait
        was asked for (``timeout`` None or > 0) and the member was made with one."""
        if self._fifo:
            return self._fifo.popleft()
        if self._starve is not None and (timeout is None or timeout > 0):
            raise self._starve()
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self._fifo.popleft() if self._fifo else None), True

    @property
    def waiting(self) -> int:
        """Frames in the FIFO."""
        return len(self._fifo)

    def shutdown(self) -> None:
        """Leave the medium (idempotent)."""
        if self in self.medium.members:
            self.medium.members.remove(self)
            self.medium.forget_routes()
        self._fifo.clear()
        super().shutdown()
