"""
An rclpy ``ActionClient`` without the goal-response race of rclpy 7.1 (ros2/rclpy#1123).

In rclpy 7.1.6 ``send_goal_async`` sends the request first and registers it afterwards; an
executor thread that takes and handles the response in between ignores it ("Ignoring
unexpected goal response") and the future never completes. The same holds for the cancel
and result requests. :class:`ActionClient` here holds one lock around sending and
registering a request and takes it before handling any response, as rclpy's later fix
(ros2/rclpy#1308) does. Use it wherever a client sends from one thread while an executor
spins in another (tests, the demo, lab scripts).
"""

from __future__ import annotations

import threading

from rclpy.action import ActionClient as _RclpyActionClient

__all__ = ['ActionClient']


class ActionClient(_RclpyActionClient):
    """
    An ``rclpy.action.ActionClient`` that registers its requests before any response is handled.

    Same constructor as ``rclpy.action.ActionClient``.
    """

    def __init__(self, *args, **kwargs) -> None:
        self._request_lock = threading.RLock()
        super().__init__(*args, **kwargs)

    def send_goal_async(self, *args, **kwargs):
        """As rclpy's, with the request registered before its response can be handled."""
        with self._request_lock:
            return super().send_goal_async(*args, **kwargs)

    def _cancel_goal_async(self, *args, **kwargs):
        with self._request_lock:
            return super()._cancel_goal_async(*args, **kwargs)

    def _get_result_async(self, *args, **kwargs):
        with self._request_lock:
            return super()._get_result_async(*args, **kwargs)

    async def execute(self, taken_data):
        """Handle responses once no request is half-registered."""
        with self._request_lock:
            pass
        return await super().execute(taken_data)
