"""OpenGL contexts: headless EGL or a glfw window, one code path.

Both kinds of :class:`GLContext` render into the same offscreen framebuffer (colour
texture + depth texture) so that everything above this module (renderer, tests,
recording) sees one pipeline; a window only adds :meth:`GLContext.present`, which blits
that framebuffer to the screen and swaps. Every GPU resource is created through a
context (or a :class:`ResourceScope` of it) and released deterministically, in reverse
order of creation, by ``release()`` or the ``with`` block.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass, field
from importlib import resources

import moderngl
import numpy as np

#: GLSL version every shader is compiled with (prepended by :func:`shader_source`).
GLSL_VERSION = "#version 330 core"


class RenderError(ValueError):
    """Rendering could not be set up or was asked something inconsistent."""


class NoDisplayError(RenderError):
    """A window was requested but there is no display to open it on."""


class GLError(RenderError):
    """OpenGL reported an error (``glGetError`` was not ``GL_NO_ERROR``)."""


def check_error(ctx: moderngl.Context, where: str) -> None:
    """Raise :class:`GLError` naming ``where`` when OpenGL has a pending error.

    Reading the error clears it (``glGetError`` semantics)."""
    err = ctx.error
    if err != "GL_NO_ERROR":
        raise GLError(f"OpenGL error {err} after {where}")


_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"([^"]+)"[ \t]*$', re.MULTILINE)


def shader_source(name: str, _seen: set | None = None) -> str:
    """The text of ``runtime/shaders/<name>`` (package data) with ``#include "x.glsl"``
    lines replaced by those files (each at most once per shader, however deep)."""
    try:
        text = (resources.files("runtime") / "shaders" / name).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RenderError(f"shader {name!r} not found in runtime/shaders/") from None
    seen = {name} if _seen is None else _seen          # one set for the whole expansion
    seen.add(name)

    def expand(m):
        inc = m.group(1)
        if inc in seen:
            return ""
        seen.add(inc)
        return shader_source(inc, seen)

    return _INCLUDE.sub(expand, text)


class ResourceScope:
    """Owns moderngl objects and releases them in reverse order of creation.

    ``track(obj)`` registers an object and returns it; ``forget(obj)`` releases one
    early (a buffer replaced by a larger one)."""

    def __init__(self, ctx: moderngl.Context):
        self.ctx = ctx
        self._objects: list = []
        self.released = False
        self.created = 0            # objects tracked so far
        self.freed = 0              # objects released so far

    @property
    def live(self) -> int:
        """Objects tracked and not yet released."""
        return len(self._objects)

    def track(self, obj):
        if self.released:
            raise RenderError("resource scope already released")
        self._objects.append(obj)
        self.created += 1
        return obj

    def forget(self, obj) -> None:
        try:
            self._objects.remove(obj)
        except ValueError:
            return
        obj.release()
        self.freed += 1

    def buffer(self, data=None, *, reserve: int = 0, dynamic: bool = False) -> moderngl.Buffer:
        return self.track(self.ctx.buffer(data, reserve=reserve, dynamic=dynamic))

    def texture(self, size, components, data=None, dtype="f1") -> moderngl.Texture:
        return self.track(self.ctx.texture(size, components, data, dtype=dtype))

    def program(self, vertex: str, fragment: str, defines: dict | None = None) -> moderngl.Program:
        """Compile ``runtime/shaders/<vertex>`` and ``<fragment>`` with ``#define``s."""
        head = GLSL_VERSION + "\n" + "".join(f"#define {k} {v}\n" for k, v in (defines or {}).items())
        try:
            prog = self.ctx.program(vertex_shader=head + shader_source(vertex),
                                    fragment_shader=head + shader_source(fragment))
        except moderngl.Error as exc:
            raise RenderError(f"shaders {vertex} + {fragment} failed to compile or link: {exc}") from None
        return self.track(prog)

    def vertex_array(self, program, content, index_buffer=None) -> moderngl.VertexArray:
        return self.track(self.ctx.vertex_array(program, content, index_buffer=index_buffer,
                                                skip_errors=True))

    def release(self) -> None:
        while self._objects:
            self._objects.pop().release()
            self.freed += 1
        self.released = True

    def abandon(self) -> None:
        """Forget the objects without calling OpenGL: their context is already gone
        (destroying a context frees everything created in it)."""
        self.freed += len(self._objects)
        self._objects.clear()
        self.released = True


@dataclass
class InputState:
    """Input gathered from a window between two frames (filled by glfw callbacks,
    consumed by camera controls; rendering never reads it).

    mouse_delta: pixels moved while a button was held, per button (left, right, middle).
    scroll: wheel steps. keys: names of keys held down (``"w"``, ``"shift"``, ...).
    """

    mouse_delta: np.ndarray = field(default_factory=lambda: np.zeros((3, 2)))
    scroll: float = 0.0
    keys: set = field(default_factory=set)
    pressed: list = field(default_factory=list)
    buttons: set = field(default_factory=set)
    cursor: tuple = (0.0, 0.0)

    def reset_frame(self) -> None:
        """Clear the per-frame accumulators (keys held stay held)."""
        self.mouse_delta[:] = 0.0
        self.scroll = 0.0
        self.pressed.clear()


_KEY_NAMES = {"W": "w", "A": "a", "S": "s", "D": "d", "Q": "q", "E": "e", "R": "r", "F": "f",
              "SPACE": "space", "LEFT_SHIFT": "shift", "RIGHT_SHIFT": "shift", "ESCAPE": "escape",
              "UP": "up", "DOWN": "down", "LEFT": "left", "RIGHT": "right", "TAB": "tab",
              "C": "c", "P": "p"}


class GLContext:
    """A moderngl context plus the offscreen framebuffer everything renders into.

    ``GLContext(640, 480)`` is headless (EGL); ``GLContext(640, 480, window=True)`` opens
    a glfw window (raises :class:`NoDisplayError` without a display). Use it as a
    context manager, or call :meth:`release`.
    """

    def __init__(self, width: int = 640, height: int = 480, *, window: bool = False,
                 title: str = "rapid-avatar", vsync: bool = False):
        width, height = int(width), int(height)
        if not (1 <= width <= 16384 and 1 <= height <= 16384):
            raise RenderError(f"frame size {width}x{height}: each side must be 1..16384 pixels")
        self.size = (width, height)
        self.window = None
        self._glfw = None
        self.input = InputState()
        if window:
            self.ctx = self._open_window(width, height, title, vsync)
        else:
            try:
                self.ctx = moderngl.create_standalone_context(backend="egl", require=330)
            except Exception as exc:   # moderngl/glcontext raise bare Exceptions here
                raise RenderError(f"headless OpenGL (EGL) is unavailable: {exc}; install Mesa's "
                                  f"EGL (libegl1 libegl-mesa0 libgl1-mesa-dri)") from None
        self.ctx.gc_mode = None
        self.scope = ResourceScope(self.ctx)
        try:
            self._color = self.scope.texture(self.size, 4)
            self._depth = self.scope.track(self.ctx.depth_texture(self.size))
            self.framebuffer = self.scope.track(self.ctx.framebuffer([self._color], self._depth))
            self.framebuffer.use()
            check_error(self.ctx, "creating the context")
        except BaseException:
            self.release()
            raise

    # -- creation ---------------------------------------------------------------

    def _open_window(self, width, height, title, vsync):
        try:
            import glfw
        except ImportError as exc:      # pragma: no cover - glfw is a dependency
            raise NoDisplayError(f"cannot open a window: glfw is not importable ({exc})") from None
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                     or os.environ.get("WAYLAND_DISPLAY")):
            raise NoDisplayError("cannot open a window: no display (DISPLAY and WAYLAND_DISPLAY "
                                 "are unset); render headless instead (e.g. --record)")
        if not glfw.init():
            raise NoDisplayError("cannot open a window: glfw could not initialise the display "
                                 f"{os.environ.get('DISPLAY', '')!r}; render headless instead")
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.RESIZABLE, False)
        win = glfw.create_window(width, height, title, None, None)
        if not win:
            glfw.terminate()
            raise NoDisplayError("cannot open a window: glfw could not create an OpenGL 3.3 "
                                 "core window on this display; render headless instead")
        glfw.make_context_current(win)
        glfw.swap_interval(1 if vsync else 0)
        self._glfw, self.window = glfw, win
        self._install_callbacks()
        try:
            return moderngl.create_context(require=330)
        except Exception as exc:     # moderngl raises bare Exceptions for context failures
            glfw.destroy_window(win)
            glfw.terminate()
            self.window = None
            raise NoDisplayError(f"cannot use the window's OpenGL context: {exc}") from None

    def _install_callbacks(self) -> None:
        glfw, st = self._glfw, self.input
        names = {getattr(glfw, f"KEY_{k}"): v for k, v in _KEY_NAMES.items()}
        buttons = {glfw.MOUSE_BUTTON_LEFT: 0, glfw.MOUSE_BUTTON_RIGHT: 1, glfw.MOUSE_BUTTON_MIDDLE: 2}

        def on_key(_w, key, _sc, action, _mods):
            name = names.get(key)
            if name is None:
                return
            if action == glfw.PRESS:
                st.keys.add(name)
                st.pressed.append(name)
            elif action == glfw.RELEASE:
                st.keys.discard(name)

        def on_button(_w, button, action, _mods):
            b = buttons.get(button)
            if b is not None:
                (st.buttons.add if action == glfw.PRESS else st.buttons.discard)(b)

        def on_cursor(_w, x, y):
            dx, dy = x - st.cursor[0], y - st.cursor[1]
            st.cursor = (x, y)
            for b in st.buttons:
                st.mouse_delta[b] += (dx, dy)

        def on_scroll(_w, _dx, dy):
            st.scroll += dy

        self._callbacks = (on_key, on_button, on_cursor, on_scroll)   # keep references alive
        glfw.set_key_callback(self.window, on_key)
        glfw.set_mouse_button_callback(self.window, on_button)
        glfw.set_cursor_pos_callback(self.window, on_cursor)
        glfw.set_scroll_callback(self.window, on_scroll)

    # -- per frame --------------------------------------------------------------

    def make_current(self) -> None:
        """Make this context the calling thread's current one (several contexts may
        live in one process; the renderer calls this before it touches the GPU)."""
        if self.ctx is None:
            raise RenderError(f"{self!r} was already released")
        if self.window is not None:
            self._glfw.make_context_current(self.window)
        else:
            self.ctx.__enter__()

    @property
    def headless(self) -> bool:
        return self.window is None

    @property
    def renderer_name(self) -> str:
        """The GL renderer string (e.g. ``llvmpipe (LLVM 15.0.6, 256 bits)``)."""
        return str(self.ctx.info["GL_RENDERER"])

    def should_close(self) -> bool:
        """True when the window was closed (or Escape pressed); always False headless."""
        if self.window is None:
            return False
        return bool(self._glfw.window_should_close(self.window)) or "escape" in self.input.keys

    def poll(self) -> InputState:
        """Process window events; returns the input gathered since the last frame."""
        if self.window is not None:
            self._glfw.poll_events()
        return self.input

    def present(self) -> None:
        """Show the finished frame: blit to the window and swap (no-op headless)."""
        if self.window is None:
            return
        # The window is not resizable, so the screen has the offscreen frame's size
        # (on a HiDPI screen the frame fills the lower-left part).
        self.ctx.copy_framebuffer(self.ctx.screen, self.framebuffer)
        self._glfw.swap_buffers(self.window)
        self.framebuffer.use()

    def finish(self) -> None:
        """Wait for the GPU to finish all submitted work (for timing)."""
        self.ctx.finish()

    def read_color(self, alpha: bool = False) -> np.ndarray:
        """(H, W, 3 or 4) uint8 of the frame, row 0 at the top."""
        self.make_current()
        comps = 4 if alpha else 3
        data = self.framebuffer.read(components=comps, dtype="f1")
        w, h = self.size
        return np.frombuffer(data, np.uint8).reshape(h, w, comps)[::-1].copy()

    def read_depth(self) -> np.ndarray:
        """(H, W) float32 window depth in [0, 1] (1 = nothing drawn), row 0 at the top."""
        self.make_current()
        data = self.framebuffer.read(components=1, attachment=-1, dtype="f4")
        w, h = self.size
        return np.frombuffer(data, np.float32).reshape(h, w)[::-1].copy()

    # -- lifetime -----------------------------------------------------------------

    def release(self) -> None:
        if getattr(self, "ctx", None) is None:
            return
        self.make_current()
        self.scope.release()
        self.ctx.release()
        self.ctx = None
        if self.window is not None:
            self._glfw.destroy_window(self.window)
            self._glfw.terminate()
            self.window = None

    def __enter__(self) -> GLContext:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        kind = "headless EGL" if self._glfw is None else "window"
        return f"GLContext({self.size[0]}x{self.size[1]}, {kind})"
