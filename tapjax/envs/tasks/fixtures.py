"""The fixture tasks: open / close the drawer, slider left / right, LED on / off, light on / off."""

from __future__ import annotations

from tapjax.envs import scene
from tapjax.envs.tasks.spec import (
    BUTTON_TOP,
    CLOSE,
    DRAWER_KNOB,
    LEVER_TIP,
    OPEN,
    SLIDER_KNOB,
    YAW_SIDE,
    YAW_ZERO,
    TaskSpec,
    Waypoint,
    grasp,
    up,
)


def _pull_knob(ref, delta):
    return (*up(), *grasp(ref, YAW_ZERO),
            Waypoint(ref, delta, CLOSE, tol=0.01, speed=0.4),
            Waypoint(ref, delta, OPEN, tol=0.03, hold=6),
            Waypoint(ref, (delta[0], delta[1], 0.10), OPEN, tol=0.02, hold=30))


def _press_button():
    return (*up(CLOSE),
            Waypoint(BUTTON_TOP, (0.0, 0.0, 0.08), CLOSE, tol=0.012),
            Waypoint(BUTTON_TOP, (0.0, 0.0, -0.002), CLOSE, tol=0.006, hold=3),
            Waypoint(BUTTON_TOP, (0.0, 0.0, 0.08), CLOSE, tol=0.02, hold=30))


def _flip_lever(sign):
    """Push the lever tip through to the other side (sign +1: toward -y, turning the light on)."""
    start, end = 0.05 * sign, -0.13 * sign
    return (*up(CLOSE),
            Waypoint(LEVER_TIP, (0.0, start, 0.08), CLOSE, YAW_SIDE, tol=0.012),
            Waypoint(LEVER_TIP, (0.0, start, -0.012), CLOSE, YAW_SIDE, tol=0.014),
            Waypoint(LEVER_TIP, (0.0, end, -0.02), CLOSE, YAW_SIDE, tol=0.01, speed=0.4),
            Waypoint(LEVER_TIP, (0.0, end, 0.10), CLOSE, YAW_SIDE, tol=0.02, hold=30))


def _set(field, value):
    def effect(s):
        setattr(s, field, value)

    return effect


def drawer(opening: bool) -> TaskSpec:
    ix = scene.ids()
    return TaskSpec(
        name="open_drawer" if opening else "close_drawer",
        program=_pull_knob(DRAWER_KNOB, (-0.165 if opening else 0.165, 0.0, 0.0)),
        success=(lambda x: x.drawer > 0.12) if opening else (lambda x: x.drawer < 0.03),
        feasible=(lambda s: not s.drawer_open) if opening else (lambda s: s.drawer_open),
        effect=_set("drawer_open", opening),
        instructions=((("open the drawer", "pull the drawer open", "pull out the drawer", "open the drawer up",
                        "pull the drawer towards you", "grab the handle and open the drawer", "draw the drawer out",
                        "pull on the drawer handle"), ("slide the drawer out",)) if opening else
                      (("close the drawer", "push the drawer shut", "push the drawer closed", "shut the drawer tight",
                        "push the drawer back", "close the drawer up", "grab the handle and close the drawer",
                        "push on the drawer handle"), ("slide the drawer in",))),
        setup=lambda q, led: (q.at[ix.drawer].set(0.0 if opening else scene.DRAWER_OPEN), led),
    )


def slider(left: bool) -> TaskSpec:
    ix = scene.ids()
    side = "left" if left else "right"
    return TaskSpec(
        name=f"move_slider_{side}",
        program=_pull_knob(SLIDER_KNOB, (0.0, 0.125 if left else -0.125, 0.0)),
        success=(lambda x: x.slider > 0.09) if left else (lambda x: x.slider < 0.03),
        feasible=(lambda s: not s.slider_left) if left else (lambda s: s.slider_left),
        effect=_set("slider_left", left),
        instructions=((f"move the slider to the {side}", f"slide the door {side}", f"push the slider to the {side}",
                       f"slide the sliding door to the {side}", f"move the door to the {side} side",
                       f"{'open' if left else 'close'} the sliding door to the {side}", f"shift the slider {side}",
                       f"pull the slider to the {side}"),
                      (f"push the sliding door {side}wards",)),
        setup=lambda q, led: (q.at[ix.slider].set(0.0 if left else scene.SLIDER_LEFT), led),
    )


def led(on: bool) -> TaskSpec:
    word = "on" if on else "off"
    return TaskSpec(
        name=f"turn_{word}_led",
        program=_press_button(),
        success=(lambda x: x.led > 0.5) if on else (lambda x: x.led < 0.5),
        feasible=(lambda s: not s.led) if on else (lambda s: s.led),
        effect=_set("led", on),
        instructions=((f"turn {word} the led", f"press the button to switch the led {word}", f"switch {word} the led",
                       f"press the button to turn the led {word}", "activate the led" if on else "deactivate the led",
                       f"turn the led {word}", "push the button so the led comes on" if on else
                       "push the button so the led goes out", f"power {word} the led"),
                      ("light up the led",) if on else ("make the led go dark",)),
        setup=lambda q, led_: (q, 0.0 * led_ if on else 0.0 * led_ + 1.0),
    )


def light(on: bool) -> TaskSpec:
    ix = scene.ids()
    word = "on" if on else "off"
    return TaskSpec(
        name=f"turn_{word}_light",
        program=_flip_lever(+1 if on else -1),
        success=(lambda x: x.light > 0.5) if on else (lambda x: x.light < 0.5),
        feasible=(lambda s: not s.light) if on else (lambda s: s.light),
        effect=_set("light", on),
        instructions=((f"turn {word} the light", f"flip the switch to turn the light {word}",
                       f"switch {word} the light",
                       f"push the lever to turn {word} the light", f"turn the light {word}",
                       f"flip the lever to switch the light {word}",
                       "move the switch to light the bulb" if on else "move the switch to put out the bulb",
                       f"power {word} the light"),
                      (f"switch the lamp {word}",)),
        setup=lambda q, led_: (q.at[ix.switch].set(-scene.SWITCH_ANGLE if on else scene.SWITCH_ANGLE), led_),
    )
