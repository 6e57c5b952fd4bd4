"""Peg insertion with a keyway: the keyway's orientation is hidden inside the base.

The colour camera looks along y (its image spans x and z); the depth camera faces the base along x (its image spans
y and z), so each of the two lateral axes is a position in one image. With the depth camera beside the colour one,
y showed only as depth, 3.75 mm a step, under the hole's 3 mm tolerance: a policy could not align it.

A gripper drives the peg through a stiff spring (the wrist and gel compliance): blocked, the arm stops once the
spring is compressed, so the blocking force shows as gel shear. World units: cm, g, s (x right, z up); y is kinematic."""
from dataclasses import dataclass

import cv2
import numpy as np
import pymunk

from .core import PHYSICS_HZ, Env
from .sensors import View, box

PEG, KEY, BASE, SHOULDER, LID = 1, 2, 4, 8, 16     # collision types, also used as filter category bits
PEG_W, PEG_L, HOLE_W = 2.0, 8.0, 2.2
CLEARANCE = (HOLE_W - PEG_W) / 2
BASE_TOP, HOLE_BOTTOM, KEY_Z = 5.0, 1.0, 1.5        # the key's underside sits KEY_Z above the peg's tip
MASS, K, MAX_COMP = 50.0, 4.0e5, 1.0                # g, dyn/cm (4 N/cm), cm of compliance before the arm stops
# The expert presses the key onto the shoulder at least this hard before it turns: the gel's spring then holds the
# peg down by >= 0.5 cm, which it drops when the key meets the keyway -- what tells touch and camera the key is in.
# (Turning on a light touch, 0.5 N, the drop was 0.04 cm: the moment to insert could not be sensed.)
PRESS_N = 2.0
CAM_D = 60.0                                        # camera distance to the base's axis (cm)
FRONT_Y = (-14.0, 14.0)                             # the depth camera's view across y (cm): the whole start box
REACH = (27.0, 13.0)                                # the arm's workspace, |x| and |y| (cm): inside both cameras' views


@dataclass
class PegConfig:
    base_range_m: float = 0.12                    # base shifted along a 12 cm line
    start_box_m: tuple = (0.40, 0.20)             # arm starts anywhere in a 40 x 20 cm box (x, y)
    distractor: str | None = None                 # None | "color" (green base) | "clutter" (objects by the base)
    step_scale: float = 5.0                       # official steps (0.75 mm, 0.3 deg) x5: episodes of ~20-50 s
    key_tol_deg: float = 3.0                      # key passes the shoulder within this angle of the keyway
    chamfer_cm: float = 0.5                       # the bevel of the hole's mouth: the hole admits the peg within its
    #   clearance plus this, in x by the bevel's shape and in y as written out (y is kinematic); the bevel then centres it
    key_error_range_deg: tuple = (20.0, 200.0)    # initial hidden angle from the key to the keyway (+phi)
    max_seconds: float = 120.0
    expert_noise: float = 1.0
    # In this share of demonstrations the expert misjudges x by 0.8-2 cm, lands on the base's top and slides the peg
    # into the hole: demonstrations that show the recovery a policy needs, as DART's noise injection does.
    recover_p: float = 0.3


class PegEnv(Env):
    default_senses = ("rgb", "depth", "tactile", "pose")
    action_names = ("hold", "+x", "-x", "+y", "-y", "-z", "+phi")
    step_sizes = np.array([0.00075, 0.00075, 0.00075, np.deg2rad(0.3)])

    def __init__(self, cfg, sensors):
        super().__init__(cfg, sensors)
        s, xr = sensors, (-28.0, 28.0)
        self.cam = View(s.rgb_size, xr, -3.0, s.rgb_noise) if "rgb" in self.streams else None
        self.dcam = (View(s.depth_size, FRONT_Y, -3.0, s.depth_noise_mm, np.uint16, 1)
                     if "depth" in self.streams else None)

    def expert(self, seed: int):
        return PegExpert(self, seed)

    # ---- physics ------------------------------------------------------------------------------------------------
    def _build(self):
        c, rng = self.cfg, self.rng
        self.bx = 100 * rng.uniform(-c.base_range_m / 2, c.base_range_m / 2)
        self.by = 0.0
        sx, sy = 100 * np.asarray(c.start_box_m) / 2
        self.g = np.array([rng.uniform(-sx, sx), rng.uniform(8.0, 12.0) + PEG_L])   # gripper (x, z): peg top
        self.gy, self.phi = rng.uniform(-sy, sy), 0.0
        self.keyway = np.deg2rad(rng.uniform(*c.key_error_range_deg))
        self.v, self.vy, self.dphi = np.zeros(2), 0.0, 0.0
        self.space = sp = pymunk.Space()
        sp.gravity, sp.iterations = (0.0, -981.0), 20
        bx, hw, ch = self.bx, HOLE_W / 2, c.chamfer_cm

        def static(pts, kind, mask):
            s = pymunk.Poly(sp.static_body, [tuple(p) for p in pts], radius=0.01)
            s.collision_type, s.friction, s.filter = kind, 0.3, pymunk.ShapeFilter(categories=kind, mask=mask)
            sp.add(s)
        static([(bx - 6, 0), (bx - hw, 0), (bx - hw, BASE_TOP - ch), (bx - hw - ch, BASE_TOP),
                (bx - 6, BASE_TOP)], BASE, PEG)
        static([(bx + hw, 0), (bx + 6, 0), (bx + 6, BASE_TOP), (bx + hw + ch, BASE_TOP),
                (bx + hw, BASE_TOP - ch)], BASE, PEG)
        static([(bx - hw, 0), (bx + hw, 0), (bx + hw, HOLE_BOTTOM), (bx - hw, HOLE_BOTTOM)], BASE, PEG)
        static(box(bx, -1, 200, 2), BASE, PEG)                                               # table
        static(box(bx, BASE_TOP - 0.25, HOLE_W, 0.5), SHOULDER, KEY)       # where the keyway is not
        static(box(bx, BASE_TOP - 0.1, HOLE_W + 2 * ch, 0.2), LID, PEG)   # mouth, closed when off in y
        self.peg = peg = pymunk.Body(MASS, float("inf"))                  # held upright by the gripper
        peg.position = (self.g[0], self.g[1] - PEG_L)
        body = pymunk.Poly(peg, box(0, PEG_L / 2, PEG_W, PEG_L).tolist(), radius=0.03)
        body.collision_type, body.filter = PEG, pymunk.ShapeFilter(categories=PEG, mask=BASE | LID)
        key = pymunk.Poly(peg, box(0, KEY_Z + 0.25, 0.8, 0.5).tolist())   # a tab inside the 2-D outline: it sticks out in y
        key.collision_type, key.filter = KEY, pymunk.ShapeFilter(categories=KEY, mask=SHOULDER)
        body.friction = key.friction = 0.3
        sp.add(peg, body, key)
        sp.on_collision(KEY, SHOULDER, pre_solve=self._gate_key, post_solve=self._key_hit)
        sp.on_collision(PEG, LID, pre_solve=self._gate_mouth)
        if self.audio:
            sp.on_collision(PEG, BASE, post_solve=self._sound, data=900.0)
        self.key_force = self.torsion = 0.0

    def _aligned(self):
        return abs(self._key_error()) < np.deg2rad(self.cfg.key_tol_deg)

    def _key_error(self):
        return (self.keyway - self.phi + np.pi) % (2 * np.pi) - np.pi

    def _gate_key(self, arb, space, data):
        arb.process_collision = not self._aligned()

    def _gate_mouth(self, arb, space, data):
        arb.process_collision = abs(self.gy - self.by) > CLEARANCE + self.cfg.chamfer_cm

    def _key_hit(self, arb, space, data):
        self.key_force = arb.total_impulse.length * PHYSICS_HZ / 1e5          # newtons
        if self.key_force > 0.05:
            self._event("key_contact")
            if self.audio and arb.is_first_contact:
                self.audio.hit(self.tick, 0.4, 1800.0)

    def _sound(self, arb, space, freq):
        if arb.is_first_contact and arb.total_impulse.length > 200:
            self.audio.hit(self.tick, min(arb.total_impulse.length / 2e4, 1.0), freq)

    def _command(self, move):
        T = 1.0 / self.control_hz
        self.v = 100 * move[[0, 2]] / T
        self.vy, self.dphi = 100 * move[1] / T, move[3] / T

    def _substep(self, dt):
        peg, inside = self.peg, self.peg.position.y < BASE_TOP - 0.05
        top = np.array([peg.position.x, peg.position.y + PEG_L])
        # the arm moves as commanded but stops where the gel and wrist can give no more (a force limit)
        self.g = np.clip(self.g + self.v * dt, top - MAX_COMP, top + MAX_COMP)
        self.g[0] = np.clip(self.g[0], -REACH[0], REACH[0])   # the arm's workspace: a policy can drive it no further
        if not inside:                                    # inside the hole the walls hold y
            self.gy = float(np.clip(self.gy + self.vy * dt, -REACH[1], REACH[1]))
        else:                                             # ... within its clearance, where the chamfer led it
            self.gy = float(np.clip(self.gy, self.by - CLEARANCE, self.by + CLEARANCE))
        rotating = self.dphi > 0
        self.phi += self.dphi * dt
        if "key_contact" in self.fired and not self.fired.get("key_aligned") and self._aligned():
            self._event("key_aligned")
        f = K * (self.g - top) - 2 * np.sqrt(K * MASS) * np.array(peg.velocity) + (0.0, MASS * 981.0)
        peg.force = tuple(f)
        self.key_force = 0.0
        self.space.step(dt)
        # twisting against the shoulder loads the gel in torsion; it relaxes once free
        target = 0.15 * min(self.key_force / 3.0, 1.0) if rotating else 0.0
        self.torsion += (target - self.torsion) * 0.3
        if peg.position.y < HOLE_BOTTOM + 0.05 and abs(peg.position.x - self.bx) < HOLE_W / 2:   # in the hole,
            self._event("peg_bottom")                     # not as low beside the base

    # ---- truth --------------------------------------------------------------------------------------------------
    def _info(self):
        f = self.fired
        stage = 2 if "key_aligned" in f else 1 if "key_contact" in f else 0
        tip = self.peg.position
        truth = {"stage": stage, "key_angle_error_deg": float(np.rad2deg(self._key_error())),
                 "key_aligned": bool(self._aligned()), "key_force_n": float(self.key_force),
                 "insertion_depth_m": float(max(0.0, BASE_TOP - tip.y) / 100),
                 "peg_tip_m": [tip.x / 100, self.gy / 100, tip.y / 100], "pose": self._pose(),
                 "base_m": [self.bx / 100, self.by / 100, BASE_TOP / 100], "events": []}
        ok = "peg_bottom" in f
        return {"truth": truth, "success": ok, "inserted": ok}

    def _terminated(self):
        return "peg_bottom" in self.fired

    def _pose_vec(self):
        return [self.g[0] / 100, self.gy / 100, self.g[1] / 100, self.phi]

    # ---- rendering ----------------------------------------------------------------------------------------------
    def _scene(self):
        rng = np.random.default_rng(11)
        base_col = (40, 160, 60) if self.cfg.distractor == "color" else (30, 30, 34)
        clutter = ([(self.bx + s * (8 + 4 * i) + rng.uniform(-1, 1), rng.uniform(1, 5), rng.uniform(1.5, 4),
                     tuple(int(v) for v in rng.integers(40, 230, 3))) for i in range(2) for s in (-1, 1)]
                   if self.cfg.distractor == "clutter" else [])
        return base_col, clutter

    def _background(self, v, depth):
        base_col, clutter = self._scene()
        img = v.buf
        ground = v.px([[0, 0]])[0, 1]
        if depth:
            img[:] = 1500
            img[ground:] = np.linspace(900, 500, img.shape[0] - ground)[:, None]
        else:
            img[:] = np.linspace(200, 165, v.h, dtype=np.uint8)[:, None, None]
            img[ground:] = (125, 95, 65)
        cv2.fillConvexPoly(img, v.px(box(self.bx, BASE_TOP / 2, 12, BASE_TOP)), 540 if depth else base_col)
        for x, w, h, col in clutter:
            cv2.fillConvexPoly(img, v.px(box(x, h / 2, w, h)), 560 if depth else col)
        p = v.px(box(self.bx, BASE_TOP / 2, 12, BASE_TOP))
        self.roi = (slice(p[:, 1].min(), p[:, 1].max() + 1), slice(p[:, 0].min(), p[:, 0].max() + 1))
        return img.copy()

    def _draw(self, v, bg, depth):
        if getattr(v, "bg", None) is None or v.bg_seed is not self.peg:
            v.bg, v.bg_seed = self._background(v, depth), self.peg
        np.copyto(v.buf, v.bg)
        s = CAM_D / (CAM_D + self.gy)                    # nearer objects look bigger
        about = (0.0, 15.0)
        tip = np.array(self.peg.position)
        d = int(10 * (CAM_D + self.gy) - 10)
        col = (d,) if depth else (190, 190, 200)
        cv2.fillConvexPoly(v.buf, v.px(box(tip[0], tip[1] + PEG_L / 2, PEG_W, PEG_L), s, about), col)
        if not depth:
            cv2.fillConvexPoly(v.buf, v.px(box(tip[0] - 0.35, tip[1] + PEG_L / 2, 0.5, PEG_L * 0.98), s, about),
                               (225, 225, 235))
        side = np.sin(self.phi)                         # the key turns with the peg; seen when facing the camera
        if np.cos(self.phi) > -0.2:
            kx = tip[0] + (PEG_W / 2 + 0.2) * side
            cv2.fillConvexPoly(v.buf, v.px(box(kx, tip[1] + KEY_Z + 0.25, 0.4 + 0.4 * abs(np.cos(self.phi)), 0.5),
                                           s, about), (d - 5,) if depth else (150, 150, 160))
        v.buf[self.roi] = v.bg[self.roi]                 # the base's front face hides the peg in the hole
        gx, gz = self.g
        cv2.fillConvexPoly(v.buf, v.px(box(gx, gz - 0.6, PEG_W + 1.4, 1.2), s, about), (d - 20,) if depth else
                           (70, 70, 80))
        p0, p1 = v.px([[gx, gz], [gx, 45]], s, about)
        cv2.line(v.buf, tuple(map(int, p0)), tuple(map(int, p1)), (d - 15,) if depth else (95, 95, 105),
                 int(2.5 * v.ppc * s))
        return v.finish(self.rng_cam)

    def _rgb(self):
        return self._draw(self.cam, None, False)

    def _depth(self):
        """Front view (camera on the -x side, facing +x): across is y, up is z, the value is distance along x."""
        v = self.dcam
        if getattr(v, "bg", None) is None or v.bg_seed is not self.peg:
            img = v.buf
            ground = v.px([[0, 0]])[0, 1]
            img[:] = 1500
            img[ground:] = np.linspace(900, 500, img.shape[0] - ground)[:, None]
            face = box(self.by, BASE_TOP / 2, 12, BASE_TOP)
            cv2.fillConvexPoly(img, v.px(face), int(10 * (CAM_D + self.bx - 6)))
            p = v.px(face)
            v.roi = (slice(p[:, 1].min(), p[:, 1].max() + 1), slice(p[:, 0].min(), p[:, 0].max() + 1))
            v.bg, v.bg_seed = img.copy(), self.peg
        np.copyto(v.buf, v.bg)
        tip = np.array(self.peg.position)
        s = CAM_D / (CAM_D + tip[0] - self.bx)              # nearer objects look bigger
        about = (self.by, 15.0)
        d = int(10 * (CAM_D + tip[0] - self.bx) - 10)
        cv2.fillConvexPoly(v.buf, v.px(box(self.gy, tip[1] + PEG_L / 2, PEG_W, PEG_L), s, about), d)
        v.buf[v.roi] = v.bg[v.roi]                           # the base's face hides the peg in the hole
        gz = self.g[1]
        cv2.fillConvexPoly(v.buf, v.px(box(self.gy, gz - 0.6, PEG_W + 1.4, 1.2), s, about), d - 20)
        p0, p1 = v.px([[self.gy, gz], [self.gy, 45]], s, about)
        cv2.line(v.buf, tuple(map(int, p0)), tuple(map(int, p1)), d - 15, int(2.5 * v.ppc * s))
        return v.finish(self.rng_cam)

    def _contact(self):
        """Gel state: the spring's offset shears the markers (blocking pushes the peg up), twisting adds torsion."""
        top = np.array(self.peg.position) + (0, PEG_L)
        off = np.clip((top - self.g) / MAX_COMP, -1, 1)                       # -1..1 of full compliance
        height = self.tactile.band(depth=0.7 + 0.3 * abs(off[1]), slope=0.5 * off[1])
        return height, (0.05 * off[0], -0.07 * off[1]), self.torsion


class PegExpert:
    """Aligns in x and y (random order, with hesitations, sometimes overshooting in x and coming back, sometimes
    misjudging x: then it lands on the base's top and slides the peg over to the hole), descends until the key meets
    the shoulder and presses it firmly (noticing it a few pushes late), turns +phi until the key
    drops into the keyway, then inserts to the bottom; a short random pause may precede each phase."""

    def __init__(self, env: PegEnv, seed: int):
        r = self.r = np.random.default_rng(seed)
        k = env.cfg.expert_noise
        self.env, self.pause = env, 0.06 * k
        self.wait = int(r.integers(0, 6))
        self.order = r.choice(["xy", "yx", "mix"])
        self.extra = int(r.integers(0, 3))                 # pushes after a firm contact before noticing the block
        self.aim = r.normal(0, 0.12 * k)                   # within the chamfer: it guides the rest
        self.overshoot = 3 * int(r.random() < 0.25 * k)    # steps past the hole in x, then corrected
        self.gaps = {p: int(r.integers(0, 3)) for p in ("descend", "rotate", "insert")}   # pauses before a phase
        # a misjudged x alignment, found out on touching the base's top (drawn after the draws above: unchanged)
        self.misjudge = float(r.uniform(0.8, 2.0) * r.choice([-1, 1])) if r.random() < env.cfg.recover_p * k else 0.0
        self.phase, self.travel = "align", None

    def _on_top(self):
        """The peg rests on the base's top beside the hole, pressed down (the gel compressed by half its travel)."""
        env, peg = self.env, self.env.peg
        pressed = env.g[1] - (peg.position.y + PEG_L) < -0.5 * MAX_COMP
        return pressed and peg.position.y > BASE_TOP - 0.1

    def _enter(self, phase):
        self.phase, self.wait = phase, self.gaps[phase]

    def act(self, obs, info=None):
        env = self.env
        step = env.scale[0] * env.step_sizes[0] * 100
        hold, sign = np.zeros(4), lambda i, s: np.eye(4)[i] * s
        if self.wait > 0:
            self.wait -= 1
            return hold
        if self.phase != "insert" and self.r.random() < self.pause:
            return hold
        if self.phase == "align":
            if self.travel is None:
                self.travel = 1.0 if env.bx + self.aim > env.g[0] else -1.0
            goal = env.bx + self.aim + self.misjudge + self.travel * self.overshoot * step
            ex, ey = env.g[0] - goal, env.gy - env.by
            if self.overshoot and abs(ex) <= step / 2:
                self.overshoot = 0                         # went past the hole: come back
                ex = env.g[0] - (env.bx + self.aim)
            moves = [(0, ex), (1, ey)] if self.order != "yx" else [(1, ey), (0, ex)]
            if self.order == "mix":
                self.r.shuffle(moves)
            for i, e in moves:
                if abs(e) > step / 2:
                    return sign(i, -np.sign(e))
            self._enter("descend")
            if self.wait:
                return self.act(obs, info)
        if self.phase == "descend":
            if self.misjudge and self._on_top():
                ex = env.g[0] - (env.bx + self.aim)    # slide along the top until the chamfer takes the peg
                if abs(ex) > step / 2:
                    return sign(0, -np.sign(ex))
                self.misjudge = 0.0
            if "key_contact" not in env.fired or env.key_force < PRESS_N:
                return sign(2, -1)
            if self.extra > 0:
                self.extra -= 1
                return sign(2, -1)
            self._enter("rotate")
            if self.wait:
                return self.act(obs, info)
        if self.phase == "rotate":
            if "key_aligned" not in env.fired:
                return sign(3, +1)
            self._enter("insert")
            if self.wait:
                return self.act(obs, info)
        if "peg_bottom" in env.fired:
            return None
        return sign(2, -1)
