"""
An rclpy ``ActionClient`` without the goal-response race of rclpy 7.1 (ros2/rclpy#1123).

In rclpy 7.1.6 ``send_goal_async`` sends the request first and registers it afterwards; an
executor thread that takes and handles the response in between ignores it ("Ignoring
unexpected goal response") and the future never completes. The same holds for the cancel
and result requests. :class:`ActionClient` here holds one lock around sending and
registering a request and takes it before handling any response, as rclpy's later fix
(ros2/rclpy#1308) does. Use it wherever a client sends from one thread while an executor
spins in another (tests, the demo, lab scripts).

rclpy also forgets a goal's feedback callback once the goal's result has come in. The
feedback and the result travel apart (a topic and a service), so feedback published just
before the result (the stage's final "done" feedback) can be handled after it, and rclpy
drops it. :class:`ActionClient` keeps the feedback callbacks of the last
``FINISHED_GOALS_KEPT`` goals whose result it asked for and hands such late feedback to
them.
"""

from __future__ import annotations

from collections import OrderedDict
import threading

from rclpy.action import ActionClient as _RclpyActionClient
from rclpy.executors import await_or_execute

__all__ = ['ActionClient', 'FINISHED_GOALS_KEPT']

#: goals (the latest whose result was asked for) whose feedback callback is kept for
#: feedback that comes after the result
FINISHED_GOALS_KEPT = 32


class ActionClient(_RclpyActionClient):
    """
    An ``rclpy.action.ActionClient`` that registers its requests before any response is handled.

    Same constructor as ``rclpy.action.ActionClient``.
    """

    def __init__(self, *args, **kwargs) -> None:
        self._request_lock = threading.RLock()
        self._kept_feedback: OrderedDict = OrderedDict()   # goal uuid -> callback
        super().__init__(*args, **kwargs)

    def send_goal_async(self, *args, **kwargs):
        """As rclpy's, with the request registered before its response can be handled."""
        with self._request_lock:
            return super().send_goal_async(*args, **kwargs)

    def _cancel_goal_async(self, *args, **kwargs):
        with self._request_lock:
            return super()._cancel_goal_async(*args, **kwargs)

    def _get_result_async(self, goal_handle):
        with self._request_lock:
            # rclpy drops the goal's feedback callback when this result comes in
            goal_uuid = bytes(goal_handle.goal_id.uuid)
            callback = self._feedback_callbacks.get(goal_uuid)
            if callback is not None:
                self._kept_feedback[goal_uuid] = callback
                self._kept_feedback.move_to_end(goal_uuid)
                while len(self._kept_feedback) > FINISHED_GOALS_KEPT:
                    self._kept_feedback.popitem(last=False)
            return super()._get_result_async(goal_handle)

    async def execute(self, taken_data):
        """Handle responses once no request is half-registered, and late feedback."""
        with self._request_lock:
            pass
        await super().execute(taken_data)
        feedback = taken_data.get('feedback')
        if feedback is not None:
            goal_uuid = bytes(feedback.goal_id.uuid)
            with self._request_lock:
                late = (None if goal_uuid in self._feedback_callbacks
                        else self._kept_feedback.get(goal_uuid))
            if late is not None:
                await await_or_execute(late, feedback)
