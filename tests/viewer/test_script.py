"""viewer.script: reading a script file (the window tests in test_app.py run scripts for real)."""

from __future__ import annotations

import json

import pytest

from export.format.errors import UserError
from viewer.script import Script, load_script


def test_load_script_rejects_bad_files(tmp_path):
    path = tmp_path / "script.json"
    path.write_text('[{"key": "r"}, {"wait": "idle"}]')
    assert load_script(path) == [{"key": "r"}, {"wait": "idle"}]
    for text, fragment in (("{", "not JSON"), ('{"key": "r"}', "JSON list"),
                           ('[{"jump": 1}]', "unknown kind 'jump'")):
        path.write_text(text)
        with pytest.raises(UserError, match=fragment):
            load_script(path)
    with pytest.raises(UserError, match="missing.json: no such file"):
        load_script(tmp_path / "missing.json")


@pytest.mark.parametrize("content, fragment", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "not a text file"),
    (b'[{"drag": "abc"}]', "drag must be"),
    (b'[{"drag": [1, 2, 3]}]', "drag must be"),
    (b'[{"resize": [0, 0]}]', "resize must be"),
    (b'[{"resize": [100000, 10]}]', "resize must be"),
    (b'[{"resize": [10.5, 10]}]', "resize must be"),
    (b'[{"key": "r", "repeat": 3}]', "key takes no 'repeat'"),
    (b'[{"wait": "forever"}]', "wait must be"),
    (b'[{"sleep": -1}]', "sleep must be"),
    (b'[{"scroll": "up"}]', "scroll must be"),
    (b'[{"drag": [0, 0, 1, 1], "button": "middle"}]', "button must be"),
    (b'[{"quit": false}]', "quit must be"),
])
def test_load_script_checks_every_step_before_the_window_opens(tmp_path, content, fragment):
    path = tmp_path / "script.json"
    path.write_bytes(content)
    with pytest.raises(UserError, match=fragment) as error:
        load_script(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_every_documented_step_loads(tmp_path):
    steps = [{"wait": "frame"}, {"wait": "idle"}, {"sleep": 0.5},
             {"drag": [0, 0, 10, 5], "button": "right", "shift": True, "steps": 3},
             {"scroll": 2, "at": [3, 4]}, {"key": "+"}, {"screenshot": "a.png"},
             {"resize": [1, 1]}, {"resize": [3840, 2160]}, {"iconify": True},
             {"restore": True}, {"quit": True}]
    path = tmp_path / "script.json"
    path.write_text(json.dumps(steps))
    assert load_script(path) == steps


class FakeApp:
    """What Script drives (viewer/script.py's docstring), recording what it was asked."""

    def __init__(self):
        self.calls = []
        self.frames = 0
        self.failed_key = None
        self.window_size = (40, 20)
        self.pending_screenshot = None
        self.controls = self

    # the Controls part
    def cursor(self, x, y):
        self.calls.append(("cursor", x, y))

    def mouse_button(self, button, pressed, shift, x, y):
        self.calls.append(("button", button, pressed, shift))

    def scroll(self, steps, x, y):
        self.calls.append(("scroll", steps, x, y))

    def key(self, name):
        return f"command for {name}"

    # the App part
    def command(self, name):
        self.calls.append(("command", name))

    def idle(self):
        return self.frames >= 2

    def request_screenshot(self, path):
        self.calls.append(("screenshot", path.name))

    def resize_window(self, width, height):
        self.calls.append(("resize", width, height))

    def iconify(self, iconified):
        self.calls.append(("iconify", iconified))


def test_script_steps_run_one_event_per_tick_in_order():
    app = FakeApp()
    script = Script([{"key": "r"}, {"drag": [0, 0, 4, 2], "steps": 2}, {"scroll": 1},
                     {"wait": "idle"}, {"screenshot": "a.png"}, {"resize": [8, 6]},
                     {"iconify": True}, {"restore": True}, {"quit": True}])
    for tick in range(1, 50):
        before = len(app.calls)
        script.tick(app)
        app.calls[before:] = [(tick, *call) for call in app.calls[before:]]  # when it came
        if tick == 8:
            app.frames = 2  # the frame the wait waits for arrives
        if script.finished:
            break
    assert script.finished
    # key: tick 1; drag: 2-5 (press, 2 moves, release); scroll: 6; wait: 7 to 9, the first
    # tick after the frame came; screenshot (none pending): 10; resize, iconify, restore: two
    # ticks each (the event, then one loop iteration for the window to see it); quit: 17
    assert app.calls == [(1, "command", "command for r"), (2, "cursor", 0.0, 0.0),
                         (2, "button", "left", True, False), (3, "cursor", 2.0, 1.0),
                         (4, "cursor", 4.0, 2.0), (5, "button", "left", False, False),
                         (6, "scroll", 1.0, 20.0, 10.0), (10, "screenshot", "a.png"),
                         (11, "resize", 8, 6), (13, "iconify", True), (15, "iconify", False),
                         (17, "command", "quit")]
