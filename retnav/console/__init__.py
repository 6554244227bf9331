"""The surgeon's console: the simulated world and the navigation loop behind a local web page.

``retnav-console`` (:mod:`retnav.console.server`) serves one page that shows the live
microscope image with the loop's overlays, takes a goal by a click on the image (as in the
paper), and can stop, retract and resume the needle. :class:`ConsoleSession`
(:mod:`retnav.console.session`) steps the world in real time in a worker thread; the web
server only reads its latest snapshot, so a slow browser never slows the control loop.
"""

from retnav.console.config import ConsoleApp, ConsoleRefused
from retnav.console.session import ConsoleSession

__all__ = ["ConsoleApp", "ConsoleRefused", "ConsoleSession"]
