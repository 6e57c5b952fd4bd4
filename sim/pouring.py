"""Pouring: a gripper tilts an opaque cup of beads over an opaque target cup standing on a scale.

World units inside pymunk are centimetres, grams and seconds (x right, z up); the API speaks metres."""
from dataclasses import dataclass

import cv2
import numpy as np
import pymunk
import pymunk.batch

from .core import Env, PHYSICS_HZ
from .sensors import View, box

SRC, TGT, FLOOR, BEAD, PILE = range(1, 6)          # collision types
PITCH = {SRC: 2600.0, TGT: 1100.0, FLOOR: 500.0, PILE: 3800.0}   # Hz of the surface each bead strikes
CUP_W, CUP_H, CUP_BOTTOM = 3.6, 12.0, -5.0           # source cylinder interior (cm, gripper frame)
TGT_W, TGT_H, SCALE_H = 7.0, 8.0, 1.5                # target cup interior, scale height
GRIP_Z, TX0, POUR_LEAD = 17.0, 3.0, 7.0              # gripper height, target x at zero offset, stream reach
SPOUT = 0.95                                         # spout gap (cm)
# gel shear per unit load (gel half-widths at 200 g): 40 g of beads moves the markers ~2.5 px in a 64 px wide touch
# image, what a soft gel shows; at 0.08 it was half a pixel, under the colour jitter's reach, and the held mass
# (initial - poured) could not be read by a policy at the small configuration's resolution
SHEAR = 0.4
# tilt-back steps from the deepest tilt that, with the stream stopped, end a pour: the demonstrator's shortest return
# is 2 (2 of 120 demonstrations; most take 4-5); one step can stop the stream without ending the pour
RETURNED_STEPS = 2
DRY_S = 0.5      # a stream with no bead leaving the cup for this long has stopped (flow_stop, the end of a pour)
WHITE, RED = (235, 235, 230), (200, 40, 35)


@dataclass
class PouringConfig:
    initial_mass_g: float = 90.0
    target_mass_g: float = 40.0
    target_offset_range_m: tuple = (0.0, 0.03)   # paper: 0-3 cm in demonstrations, 0-6 cm at test
    distractor: str | None = None                # None | "color" (red cups) | "clutter" (objects by the target)
    step_scale: float | tuple = 5.0              # official steps (0.75 mm, 0.2 deg) x5 (or per axis x, y, z, phi)
    bead_mass_g: float = 0.5
    bead_radius_cm: float = 0.18
    success_tol_g: float = 5.0
    max_seconds: float = 120.0
    expert_noise: float = 1.0                    # scales the scripted expert's randomness


class PouringEnv(Env):
    default_senses = ("rgb", "audio", "tactile", "pose")
    action_names = ("hold", "+x", "-x", "+phi", "-phi")
    step_sizes = np.array([0.00075, 0.0, 0.0, np.deg2rad(0.2)])

    def __init__(self, cfg, sensors):
        super().__init__(cfg, sensors)
        s, xr = sensors, (-24.0, 24.0)
        self.cam = View(s.rgb_size, xr, -3.0, s.rgb_noise) if "rgb" in self.streams else None
        self.dcam = (View(s.depth_size, xr, -3.0, s.depth_noise_mm, np.uint16, 1)
                     if "depth" in self.streams else None)
        self.buf = pymunk.batch.Buffer()

    def expert(self, seed: int):
        return PouringExpert(self, seed)

    # ---- physics ------------------------------------------------------------------------------------------------
    def _build(self):
        c, rng = self.cfg, self.rng
        self.space = sp = pymunk.Space()
        sp.gravity, sp.iterations = (0.0, -981.0), 10
        sp.use_spatial_hash(2 * c.bead_radius_cm, 2000)
        self.tx = TX0 - 100 * rng.uniform(*c.target_offset_range_m)
        tx = self.tx

        def slab(x0, x1, z0, z1, kind):
            s = pymunk.Poly(sp.static_body, [(x0, z0), (x1, z0), (x1, z1), (x0, z1)], radius=0.02)
            s.collision_type, s.friction, s.elasticity = kind, 0.5, 0.0
            sp.add(s)
        slab(-80, 80, -5, 0, FLOOR)
        slab(-85, -80, -5, 60, FLOOR); slab(80, 85, -5, 60, FLOOR)
        slab(tx - 5, tx + 5, 0, SCALE_H, TGT)                                  # scale pan = cup bottom
        for x0 in (tx - TGT_W / 2 - 0.4, tx + TGT_W / 2):                      # thick walls: no tunnelling
            slab(x0, x0 + 0.4, SCALE_H, SCALE_H + TGT_H, TGT)

        self.cup = cup = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        cup.position = (0.0, GRIP_Z)
        sp.add(cup)
        r, hw, b = 0.15, CUP_W / 2 + 0.15, CUP_BOTTOM - 0.15
        top = CUP_BOTTOM + CUP_H
        # a spout: the rim is covered but for a gap on the pouring side, so beads leave as a steady stream
        # (flow through an orifice barely depends on the fill) instead of avalanching over the whole lip
        for a, bb in (((-hw, b), (hw, b)), ((-hw, b), (-hw, top)), ((hw, b), (hw, top)), ((-hw, top), (hw - SPOUT, top))):
            s = pymunk.Segment(cup, a, bb, r)
            s.collision_type, s.friction, s.elasticity = SRC, 0.3, 0.0
            sp.add(s)

        n, rb = int(round(c.initial_mass_g / c.bead_mass_g)), c.bead_radius_cm
        pitch = 2 * rb * 1.05
        cols = int((CUP_W - 2 * rb) / pitch) + 1
        self.beads = []
        for i in range(n):
            row, col = divmod(i, cols)
            x = -CUP_W / 2 + rb + col * pitch + (row % 2) * pitch / 3 + rng.uniform(-0.02, 0.02)
            z = GRIP_Z + CUP_BOTTOM + rb + row * pitch * 0.95
            body = pymunk.Body(c.bead_mass_g, pymunk.moment_for_circle(c.bead_mass_g, 0, rb))
            body.position = (x, z)
            s = pymunk.Circle(body, rb)
            s.collision_type, s.friction, s.elasticity = BEAD, 0.1, 0.0
            sp.add(body, s)
            self.beads.append(s)
        self.kind = np.full(n, BEAD)
        if self.audio:   # only impacts that make sound get a Python callback (bead-bead would cost ~3x)
            for other in PITCH:
                sp.on_collision(BEAD, other, post_solve=self._sound, data=other)
        for _ in range(int(0.8 * PHYSICS_HZ)):                                  # settle before t = 0
            sp.step(1.0 / PHYSICS_HZ)
        if self.audio:
            self.audio.pending = []
        self.angle_min = 0.0
        self.t_exit = None
        self._state_tick = -1
        self._refresh()
        self._background()

    def _sound(self, arb, space, surface):
        if arb.is_first_contact:
            imp = arb.total_impulse.length
            if imp > 5.0:
                f = PITCH[surface]
                if surface == TGT:   # the air column above the beads shortens as the cup fills: pitch rises
                    f *= 1.0 + 1.5 * self.in_tgt.mean()
                self.audio.hit(self.tick, min(imp / 400.0, 1.0) * 0.5, f)

    def _command(self, move):
        cup, T = self.cup, 1.0 / self.control_hz
        x = float(np.clip(cup.position.x + 100 * move[0], -20.0, 15.0))
        a = float(np.clip(cup.angle + move[3], -np.deg2rad(135), np.deg2rad(10)))
        cup.velocity = ((x - cup.position.x) / T, 0.0)       # move smoothly over the tick: no tunnelling
        cup.angular_velocity = (a - cup.angle) / T
        if move[3] > 0 and "flow_start" in self.fired:
            self._event("return_start")

    def _substep(self, dt):
        self.space.step(dt)
        self.angle_min = min(self.angle_min, self.cup.angle)
        if (self.tick + 1) % (PHYSICS_HZ // 30) == 0:
            self._refresh(self.tick + 1)
            self._flow_events()

    def _refresh(self, tick=None):
        """Read every bead's state in one batch call and sort beads into source / target / elsewhere."""
        tick = self.tick if tick is None else tick
        if self._state_tick == tick:
            return
        self._state_tick = tick
        F = pymunk.batch.BodyFields
        self.buf.clear()
        pymunk.batch.get_space_bodies(self.space, F.POSITION | F.VELOCITY, self.buf)
        st = np.frombuffer(self.buf.float_buf()).reshape(-1, 4)[-len(self.beads):]   # beads were added last
        self.pos, vel = st[:, :2], st[:, 2:]
        cx, cz = self.cup.position
        c, s = np.cos(-self.cup.angle), np.sin(-self.cup.angle)
        lx = c * (self.pos[:, 0] - cx) - s * (self.pos[:, 1] - cz)
        lz = s * (self.pos[:, 0] - cx) + c * (self.pos[:, 1] - cz)
        self.in_src = (np.abs(lx) < CUP_W / 2 + 0.3) & (lz > CUP_BOTTOM - 0.3) & (lz < CUP_BOTTOM + CUP_H)
        self.in_tgt = ((np.abs(self.pos[:, 0] - self.tx) < TGT_W / 2) & (self.pos[:, 1] > SCALE_H - 0.1)
                       & (self.pos[:, 1] < SCALE_H + TGT_H))
        resting = ~self.in_src & (np.einsum("ij,ij->i", vel, vel) < 15.0 ** 2)
        for i in np.flatnonzero(resting & (self.kind == BEAD)):   # settled beads go quiet: no more callbacks
            self.beads[i].collision_type = PILE
            self.kind[i] = PILE
        self.moving = ~self.in_src & ~resting

    def _flow_events(self):
        n_src = int(self.in_src.sum())
        t = (self.tick + 1) / PHYSICS_HZ
        if n_src < getattr(self, "_n_src", n_src):
            self._event("flow_start", t)
            self.t_exit = t
        self._n_src = n_src
        if "return_start" in self.fired and self._dry(t):
            self._event("flow_stop", self.t_exit)   # stamped when the last bead left, found DRY_S later

    def _dry(self, t: float) -> bool:
        """Nothing has left the cup for DRY_S at time t (and something had)."""
        return self.t_exit is not None and t - self.t_exit >= DRY_S

    # ---- truth --------------------------------------------------------------------------------------------------
    def _info(self):
        self._refresh()
        m, c = self.cfg.bead_mass_g, self.cfg
        poured = float(self.in_tgt.sum() * m)
        stage = (3 if "return_start" in self.fired else 2 if "flow_start" in self.fired
                 else 1 if self.angle_min < -1e-3 else 0)
        truth = {"stage": stage, "poured_mass_g": poured, "source_mass_g": float(self.in_src.sum() * m),
                 "spilled_mass_g": float((~self.in_src & ~self.in_tgt).sum() * m),
                 "in_flight_g": float(self.moving.sum() * m), "scale_g": poured,
                 "cup_angle_deg": float(np.rad2deg(self.cup.angle)), "pose": self._pose(),
                 "target_x_m": self.tx / 100, "events": []}
        err = abs(poured - c.target_mass_g)
        return {"truth": truth, "success": err <= c.success_tol_g, "error_g": err,
                "target_mass_g": c.target_mass_g, "initial_mass_g": c.initial_mass_g}

    def _terminated(self):
        """The pour is over once the cup has been tilted back (RETURNED_STEPS from its deepest tilt, the shortest
        demonstrated return) and nothing has left it for DRY_S, or once it is empty. A single tilt-back step that
        stops the stream for a moment is not an end: the policy may still tilt forward again, as a robot would."""
        if not self.in_src.any():
            return True
        stopped = self._dry(self.tick / PHYSICS_HZ) and not self.moving.any()
        returned = self.cup.angle - self.angle_min >= (RETURNED_STEPS - 0.5) * self.step_sizes[3] * self.scale[3]
        return "flow_stop" in self.fired and stopped and returned

    def _pose_vec(self):
        x, z = self.cup.position
        return [x / 100, 0.0, z / 100, self.cup.angle]

    # ---- rendering ----------------------------------------------------------------------------------------------
    def _background(self):
        cup_col = RED if self.cfg.distractor == "color" else WHITE
        self.cup_col = cup_col
        rng = np.random.default_rng(7)   # scene dressing is fixed, only the target moves
        tx = self.tx
        clutter = ([(tx + 8 + 3 * i + rng.uniform(-1, 1), rng.uniform(1.5, 4), tuple(int(v) for v in
                    rng.integers(30, 220, 3))) for i in range(3)] if self.cfg.distractor == "clutter" else [])
        if self.cam:
            v = self.cam
            img = v.buf
            img[:] = np.linspace(205, 170, v.h, dtype=np.uint8)[:, None, None]  # wall, lit from above
            cv2.fillConvexPoly(img, v.px(box(0, -10, 200, 20)), (120, 90, 60))      # table
            cv2.fillConvexPoly(img, v.px(box(tx, SCALE_H / 2, 10, SCALE_H)), (60, 60, 65))
            self._cylinder(img, v, tx, SCALE_H + TGT_H / 2, TGT_W + 0.8, TGT_H, cup_col)
            for x, h, col in clutter:
                cv2.fillConvexPoly(img, v.px(box(x, h / 2, 2.0, h)), col)
            self.bg = img.copy()
        if self.dcam:
            v = self.dcam
            d = v.buf
            d[:] = 1400
            cv2.fillConvexPoly(d, v.px(box(0, -10, 200, 20)), 700)
            d[v.px([[0, 0]])[0, 1]:] = np.linspace(700, 500, d.shape[0] - v.px([[0, 0]])[0, 1])[:, None]
            p = v.px(box(tx, SCALE_H + TGT_H / 2, TGT_W + 0.8, TGT_H))
            x0, x1, y0, y1 = p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()
            u = np.linspace(-1, 1, x1 - x0)                                      # cylinder: nearer at the axis
            d[y0:y1, x0:x1] = (1000 - 39 * np.sqrt(np.clip(1 - u * u, 0, 1)))[None, :]
            cv2.fillConvexPoly(d, v.px(box(tx, SCALE_H / 2, 10, SCALE_H)), 950)
            for x, h, _ in clutter:
                cv2.fillConvexPoly(d, v.px(box(x, h / 2, 2.0, h)), 930)
            self.dbg = d.copy()

    @staticmethod
    def _cylinder(img, v, cx, cz, w, h, col, angle=0.0, pivot=None):
        """An opaque cylinder seen from the side: a shaded rectangle with a highlight stripe."""
        cv2.fillConvexPoly(img, v.px(box(cx, cz, w, h, angle, pivot)), tuple(int(c * 0.82) for c in col))
        cv2.fillConvexPoly(img, v.px(box(cx - 0.15 * w, cz, 0.3 * w, 0.97 * h, angle, pivot)), col)

    def _arm(self):
        (x, z), a = self.cup.position, self.cup.angle
        return x, z, a, box(x, z, CUP_W + 1.6, 1.2, a, (x, z))

    def _rgb(self):
        self._refresh()
        v = self.cam
        np.copyto(v.buf, self.bg)
        r = max(1, int(round(self.cfg.bead_radius_cm * v.ppc)))
        for px, py in v.px(self.pos[~self.in_src & ~self.in_tgt]):   # beads inside either cup are hidden
            cv2.circle(v.buf, (int(px), int(py)), r, (150, 150, 160), -1)
        x, z, a, finger = self._arm()
        self._cylinder(v.buf, v, x, z + CUP_BOTTOM + CUP_H / 2 - 0.15, CUP_W + 0.6, CUP_H + 0.3, self.cup_col,
                       a, (x, z))
        cv2.fillConvexPoly(v.buf, v.px(finger), (70, 70, 80))
        p0, p1 = v.px([[x, z], [x, 40]])
        cv2.line(v.buf, tuple(map(int, p0)), tuple(map(int, p1)), (90, 90, 100), int(2.5 * v.ppc))
        return v.finish(self.rng_cam)

    def _depth(self):
        self._refresh()
        v = self.dcam
        np.copyto(v.buf, self.dbg)
        r = max(1, int(round(self.cfg.bead_radius_cm * v.ppc)))
        for px, py in v.px(self.pos[~self.in_src & ~self.in_tgt]):
            cv2.circle(v.buf, (int(px), int(py)), r, 1000, -1)
        x, z, a, finger = self._arm()
        cv2.fillConvexPoly(v.buf, v.px(box(x, z + CUP_BOTTOM + CUP_H / 2, CUP_W + 0.6, CUP_H, a, (x, z))), 972)
        cv2.fillConvexPoly(v.buf, v.px(finger), 955)
        p0, p1 = v.px([[x, z], [x, 40]])
        cv2.line(v.buf, tuple(map(int, p0)), tuple(map(int, p1)), 960, int(2.5 * v.ppc))
        return v.finish(self.rng_cam)

    def _contact(self):
        """Gel state from the held load: weight shears the markers, the beads' lever arm twists them."""
        self._refresh()
        m = self.cfg.bead_mass_g
        x0 = self.cup.position.x
        held = 60.0 + m * self.in_src.sum()                                        # cup + beads, grams
        com = self.cup.local_to_world((0, CUP_BOTTOM + CUP_H / 2)).x - x0
        torque = 60.0 * com + m * (self.pos[self.in_src, 0] - x0).sum()          # g cm about the grip
        a = self.cup.angle
        k = held / 200.0
        shear = (-np.sin(a) * SHEAR * k, np.cos(a) * SHEAR * k)
        height = self.tactile.band(depth=0.6 + 0.25 * k, slope=float(np.clip(torque / 600.0, -1, 1)))
        return height, shear, float(np.clip(torque / 600.0, -1, 1)) * 0.12


class PouringExpert:
    """Pours like the paper's demonstrations: after a few idle steps aligns with -x (sometimes overshooting and
    correcting with +x), pauses, tilts with one unbroken run of -phi until beads flow, holds (tilting one step
    further, now and then, when the stream dries up), and tilts back with +phi once the scale, plus what the
    felt outflow says is still on its way, reaches the target."""

    def __init__(self, env: PouringEnv, seed: int):
        r = self.r = np.random.default_rng(seed)
        k = env.cfg.expert_noise
        self.env = env
        self.aim = POUR_LEAD + r.normal(0, 0.4 * k)                     # cm left of the target's axis
        self.pause = 0.06 * k                                            # chance of a hesitation while aligning
        self.wait = int(r.integers(0, 8))                                # idle steps before moving
        self.wait_tilt = int(r.integers(0, 4))                           # pause between aligning and tilting
        self.react = int(r.random() < 0.3 * k)                           # late to notice the first beads
        self.gain = 2.3 + r.normal(0, 0.1 * k)                           # outflow still to come, per g/step felt
        self.overshoot = r.random() < 0.2 * k
        self.phase, self.src, self.since_tilt = "align", [], 0

    def act(self, obs, info=None):
        env = self.env
        truth = (info or env.info())["truth"]
        self.src.append(truth["source_mass_g"])                         # the held load, felt through the gel
        step_cm = env.scale[0] * env.step_sizes[0] * 100
        hold, sign = np.zeros(4), lambda i, s: np.eye(4)[i] * s
        if self.wait > 0:
            self.wait -= 1
            return hold
        if self.phase == "align":
            if self.r.random() < self.pause:
                return hold
            err = env.cup.position.x - (env.tx - self.aim)
            if self.overshoot and err < 0:
                self.overshoot = False
                err -= 3 * step_cm
            if err > step_cm / 2:
                return sign(0, -1)
            if err < -step_cm / 2:
                return sign(0, +1)
            self.phase, self.wait = "tilt", self.wait_tilt
            if self.wait:
                return self.act(obs, info)
        if self.phase == "tilt":
            if "flow_start" not in env.fired:
                return sign(3, -1)
            if self.react > 0:
                self.react -= 1
                return sign(3, -1)
            self.phase = "hold"
        if self.phase == "hold":
            self.since_tilt += 1
            out = self.src
            d1 = max(out[-2] - out[-1], 0.0) if len(out) > 1 else 0.0   # outflow over the last step
            rate = (out[-4] - out[-1]) / 0.6 if len(out) > 4 else 0.0
            # the scale lags the stream: what leaves the cup now keeps arriving after the tilt-back starts
            if truth["scale_g"] + self.gain * d1 >= env.cfg.target_mass_g:
                self.phase = "return"
            elif self.since_tilt > 4 and rate < 2.0 and truth["in_flight_g"] < 1.0:
                self.since_tilt = 0
                return sign(3, -1)                                  # stream dried up: tilt a little further
            else:
                return hold
        if "flow_stop" in env.fired:
            return None
        return sign(3, +1)
