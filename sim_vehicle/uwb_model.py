"""UWB two-way-ranging error model: what a DW1000-class module reports for a link a→b.

Geometry first (deterministic, ``link_geometry``): for every segment a_i→b_i of true length d_i,
the chord L_ik through each region k that is not free space — every obstacle polygon (clipped to
the floor, overlaps counted once) and the outside of the floor outline — by clipping the segment
against the regions' convex pieces, and the length D_i of the shortest path around the material
(visibility graph over the corners of free space; D_i = d_i in LOS) (``MaterialMap``).

Which path the receiver detects first: the direct one, through the material, when its
penetration loss fits in the link budget, else the path around the material:

    A_ik = α_k·L_ik + 2·T_k,   A_i = Σ_k A_ik ≤ P_LOS(d_i) − S     (direct path detected)

with α_k the attenuation rate of region k's material, T_k the loss of each air/material
interface (``sim_vehicle.materials``, ITU-R P.2040-2 Table 3; metal: α = ∞) and S the
receiver's sensitivity. A region that loses less than A_ref acts as a fraction of a full
obstacle on the total level, the first-path gap and the detection bias (a thin partition lets
most of the energy through, so the whole channel drops with it):

    s_ik = min(1, A_ik / A_ref)                                    (A_ref = 0: s = 1, ideal)

Then the draws (``UwbErrorModel.sample``), one set per trial:

    dis_i = d_i + ε_i + Σ_k [ L_ik·(√εr_ik − 1) + s_ik·β_ik ]     NLOS, direct path detected
    dis_i = d_i + ε_i + (D_i − d_i) + γ_i                         NLOS otherwise
    dis_i = d_i + ε_i + λ_i + B_i·ν_i                             LOS
            ε_i ~ N(0, σ² + (k_σ·d_i)²),  εr_ik ~ U(εr_min, εr_max)·εr'_k/εr'_concrete,
            β_ik ~ Exp(μ_fp),  γ_i ~ Exp(μ_detour),  λ_i ~ Exp(μ_LOS),
            B_i ~ Bernoulli(p_mp) (a strong multipath component),  ν_i ~ Exp(μ_mp)
    dis_i = NaN  if d_i > max_range_m, if there is no way around, with dropout_probability,
                 or if P_i < S_decode (the packet is not decoded)

    P_i  = P_tx − PL(d_i) − L_obs·Σ_k s_ik + s_i,   s_i ~ N(0, σ_s²)   (total received power, dBm)
    PL(d) = 20·log10(4π·f_c·d0 / c) + 10·η·log10(max(d, d0)/d0)
    rx_i = q(P_i),  fp_i = q(P_i − g_i),  q: rounding to NLink's 0.5 dB steps
    g_i  = clip(N(g_LOS, σ_g²) + B_i·Exp(μ_g,mp), 0, g_LOS,max)                    LOS
    g_i  = g_LOS-draw + g_NLOS,min + Σ_k s_ik·(δ + Exp(μ_g,NLOS))                  NLOS

Realistic defaults (``UwbErrorModel()``): g_LOS,max = ∞ and g_NLOS,min = 0, so the gaps
overlap as on hardware: a LOS link with strong multipath reads > 6 dB, and an NLOS link
through thin material (small s) reads < 6 dB. On the paper floor the hint ``rx − fp > 6 dB``
is wrong on about 6 % of LOS and 10 % of NLOS links, inside the 5–15 % that classifiers on
measured data misclassify (Decawave APS006 Part 3: < 6 dB suggests LOS, > 10 dB NLOS,
between ambiguous; Maranò, Gifford, Wymeersch & Win, IEEE JSAC 28(7) 2010).

The ideal model (``UwbErrorModel.ideal()``, scenario ``uwb: {ideal: true}``, ``--ideal``) is
the same code with the parameter set ``UwbErrorModel.IDEAL``: every region concrete, s = 1,
g_LOS,max = 5.5 dB and g_NLOS,min = 6.5 dB (the hint holds exactly, with half a dB to spare
on either side for NLink's 0.5 dB steps), k_σ = μ_LOS = p_mp = 0, S_decode = −∞, no rounding.
It draws the very ranges and RX levels the model drew before these sources existed.

Every default and its source: ``docs/error_model.md``.

Through the material
--------------------
* **Propagation delay.** A wave crossing L metres of a dielectric of relative permittivity εr
  travels at c/√εr, so it arrives L·(√εr − 1) later than through air (group delay of a
  low-loss dielectric; ITU-R P.2040-2 §2.1). εr is drawn per link and per region, since the
  composition of a block (aggregate, moisture, voids) is unknown. εr_min = 5, εr_max = 9:
  concrete. ITU-R P.2040-2 Table 3 gives εr' = 5.24 for concrete (1–100 GHz), the low end of
  the span; moisture raises it, and measured building concretes and masonry spread over
  roughly 4–9 (compilations in ITU-R P.2040 §3). E[√εr − 1] = 1.64 for U(5, 9): a 1 m chord
  costs 1.6 m on average, 1.2–2.0 m at the extremes.
* **First-path detection bias.** Behind material the direct pulse is weak, and the leading
  edge detector crosses its threshold late or locks onto a later multipath component: a
  positive, exponentially distributed excess per region crossed (Bellusci, Janssen, Yan &
  Tiberius, Research Letters in Electronics 2009, Gaussian + exponential NLOS TOA error;
  Jourdan, Dardari & Win, IEEE TAES 44(2) 2008; O'Lone, Dhillon & Buehrer, IEEE GLOBECOM
  2019, on why the first-arriving single-bounce excess is exponential). μ_fp = 0.5 m: DW1000
  through-wall errors are tens of centimetres to about a metre where the material delay of a
  0.1–0.3 m wall is only 0.1–0.4 m (Barral, Escudero, García-Naya & Maneiro-Catoira, Sensors
  19(16):3464, 2019; Decawave APS006 Part 2), leaving about half a metre to detection.
  Exp(0.5 m) has median 0.35 m and 95th percentile 1.5 m.
* **Attenuation.** ITU-R P.2040-2 Table 3 concrete, σ = 0.0462·f^0.7822 S/m (f in GHz):
  0.20 S/m at 6.49 GHz; attenuation rate 1636·σ/√εr' (P.2040 eq. 27) = 143 dB/m. T = 0.72 dB
  is the normal-incidence transmission loss 1 − |Γ|², Γ = (1 − √εr')/(1 + √εr'). So 0.2 m of
  wall costs about 30 dB and a metre-thick block far more than the whole link budget.
* **Sensitivity** S = −106 dBm: about what a DW1000 decodes at 110 kbps (DW1000 datasheet,
  typical; some −93 dBm at 6.8 Mbps). With −14.3 dBm EIRP that leaves 23 dB of margin at 10 m
  and 9 dB at 50 m: the direct path survives thin partitions at short range, never a block.

Around the material
-------------------
When the direct path is lost (an "undetected direct path", Alavi & Pahlavan, IEEE Comm.
Letters 10(4) 2006), the earliest energy left has gone around the material: diffracted at its
corners or reflected. No path around is shorter than D_i, so its excess is D_i − d_i plus
γ ~ Exp(μ_detour): a diffracted first path is 10–30 dB below LOS (knife-edge loss, ITU-R
P.526) and the detector often locks onto a later reflection. μ_detour = 1 m, twice μ_fp, within
the "tens of centimetres to several metres" of DW1000 NLOS measurements (Barral et al. 2019).

The paper's premise
-------------------
``sensitivity_dbm = −inf`` is an ideal receiver: every direct path is detected, however much
material it crosses. That is what the paper's perimeter experiment needs for its > 10 m (its
anchors are 35–73 m from the tag, behind blocks metres thick): the error then comes from the
delay through the blocks. With a real sensitivity those links go around the blocks, whose
detours on the paper floor are only 0.1–1.1 m longer than the straight line.

Link budget and RSSI
--------------------
* DW1000 transmit spectral density limit −41.3 dBm/MHz over 499.2 MHz gives an EIRP of
  −14.3 dBm (DW1000 datasheet; FCC/ETSI UWB mask). Channel 5, f_c = 6489.6 MHz: free-space
  loss at d0 = 1 m is 48.7 dB, so LOS levels are −63 dBm at 1 m, −83 dBm at 10 m, −95 dBm at
  40 m with η = 2, the −80…−100 dBm a DW1000 reports indoors (DW1000 User Manual §4.7.1–4.7.2
  for the RX and first-path level estimates). The manual notes the RX estimate reads low above
  about −85 dBm; that compression is not modelled.
* L_obs = 10 dB per obstacle on the total level: most of the energy that reaches the receiver
  behind a block has gone around it, so the total level drops far less than the direct path.
* L_obs·s_k: a 0.2 m drywall partition (A = 10 dB, s = 0.5) takes 5 dB off the total level,
  a concrete wall or block (s = 1) 10 dB.
* RX − FP gap: Decawave APS006 Part 3 ("DW1000 diagnostics for NLOS channels"): a difference
  below 6 dB suggests LOS, above 10 dB NLOS, between ambiguous. g_LOS = 2.5 ± 1.5 dB. A strong
  multipath component (p_mp = 0.1 of LOS links) adds Exp(5 dB) to the gap and Exp(0.3 m) to the
  range: the leading edge merges with a reflection close behind the direct path (Decawave
  APS011 "Sources of error in DW1000 based TWR", multipath; Barral et al. 2019 measured LOS
  errors of 0.1–0.3 m in cluttered rooms). NLOS: δ = 4 dB plus Exp(4 dB) of extra first-path
  attenuation per full obstacle, so a single concrete obstacle averages 10.5 dB (APS006's
  "likely NLOS" side), and a drywall partition about 6.5 dB: in the ambiguous band.
* LOS σ = 0.1 m: calibrated DW1000 TWR (DW1000 datasheet, ±10 cm; facts.md). The Crazyflie LPS
  filter assumes 0.25 m, a conservative figure for uncalibrated antennas. It grows with range
  as the SNR falls (leading-edge jitter ∝ 1/√SNR, APS011): k_σ = 2 mm per metre in quadrature,
  4 cm at 20 m, 8 cm at 40 m (order of magnitude of measured DW1000 TWR spreads, e.g. Jiménez &
  Seco, IPIN 2016; not fitted to one data set). λ ~ Exp(5 cm): the small positive LOS bias of
  unresolved multipath.
* Decoding: a packet whose total level is below S_decode = −106 dBm (the sensitivity above)
  is lost, so a long link behind obstacles drops out instead of ranging.

Every trial draws εr, β, γ, ε and the levels afresh: each is an independent realisation of a link
whose material is unknown (an ensemble over buildings), not a time series of one static link.
All lengths in m, powers in dBm, vectorised over any leading shape of the segment arrays.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from . import kernels
from .materials import DEFAULT_MATERIAL, MATERIAL_NAMES, MATERIALS, code, table

SPEED_OF_LIGHT_M_S = 299_792_458.0
NLOS_HINT_DB = 6.0  # rx − fp above this suggests NLOS (Decawave APS006 Part 3)
NLOS_MIN_GAP_DB = 6.5  # every NLOS gap exceeds this, so it still reads > 6 dB in 0.5 dB steps
LOS_MAX_GAP_DB = 5.5  # every LOS gap is at most this, so it never reads > 6 dB
CHORD_EPS_M = 1e-6  # a chord shorter than this is a graze, not a crossing
REACH_CACHE_POINTS = 20_000  # corner visibility kept for this many end points (≈ 20 MB)
BOX_MARGIN_M = 1e-6  # a piece whose box is farther than this from a segment's is not clipped
INTERFACE_LOSS_DB = 0.72  # normal-incidence air→concrete transmission loss, 1 − |Γ|², εr 5.24
CONCRETE = code("concrete")


def itu_concrete(frequency_hz: float) -> tuple[float, float]:
    """(εr', σ in S/m) of concrete, ITU-R P.2040-2 Table 3: εr' = 5.24, σ = 0.0462·f^0.7822."""
    m = MATERIALS["concrete"]
    return m.permittivity(frequency_hz), m.conductivity_s_m(frequency_hz)


class SegmentWorld(Protocol):
    """What the model needs of a world: the floor outline and the obstacle polygons."""

    area: shapely.Polygon
    obstacles: list[shapely.Polygon]


# ----- geometry: chords through material --------------------------------------------------------
def _convex_pieces(geom: shapely.Geometry) -> list[np.ndarray]:
    """Counter-clockwise vertex rings (k, 2) of convex pieces that tile ``geom``."""
    polygons = [g for g in shapely.get_parts(geom) if isinstance(g, shapely.Polygon) and g.area]
    rings = []
    for poly in polygons:
        convex = not poly.interiors and poly.convex_hull.area - poly.area <= 1e-9 * poly.area
        triangles = None if convex else shapely.constrained_delaunay_triangles(poly)
        parts = [poly] if convex else shapely.get_parts(triangles)
        for part in parts:
            ring = np.asarray(shapely.orient_polygons(part).exterior.coords)[:-1]
            rings.append(ring)
    return rings


def _unique_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of (M, 2) points and the index of each row among them (a 1-D sort)."""
    keys, inverse = np.unique(
        np.ascontiguousarray(points).view(np.complex128).reshape(-1), return_inverse=True
    )
    return np.stack([keys.real, keys.imag], axis=1), inverse.reshape(-1)


def _reflex_corners(free: shapely.Geometry, offset_m: float = 1e-3) -> np.ndarray:
    """(V, 2) corners where free space turns around material, nudged ``offset_m`` into it."""
    nodes = []
    for poly in shapely.get_parts(shapely.orient_polygons(free)):  # free space on the left
        for ring in [poly.exterior, *poly.interiors]:
            v = np.asarray(ring.coords)[:-1]
            e_in = v - np.roll(v, 1, axis=0)
            e_out = np.roll(v, -1, axis=0) - v
            turn = e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]

            def left(e: np.ndarray) -> np.ndarray:
                n = np.stack([-e[:, 1], e[:, 0]], axis=1)
                return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

            into_free = left(e_in) + left(e_out)
            into_free /= np.maximum(np.linalg.norm(into_free, axis=1, keepdims=True), 1e-300)
            nodes.append((v + offset_m * into_free)[turn < -1e-12])  # right turn: a corner
    out = np.concatenate(nodes) if nodes else np.zeros((0, 2))
    return out[shapely.contains_xy(free, out[:, 0], out[:, 1])] if len(out) else out


class MaterialMap:
    """The regions of a world that are not free space, as convex pieces for segment clipping.

    Region k < R − 1 is obstacle k clipped to the floor, minus the obstacles before it (so an
    overlap is counted once); region R − 1 is everything outside the floor outline. The chord of
    a segment through a convex piece comes from Cyrus–Beck clipping against its half-planes
    nᵀx ≤ c; the outside chord is the segment length minus its chord inside the floor's pieces.
    The clipping is compiled (``kernels.inside_fractions``, and ``kernels.material_free`` for
    :meth:`clear`, which stops at the first piece that settles it), with the numbers of the
    numpy form it replaced.
    """

    _cache: ClassVar[weakref.WeakKeyDictionary] = weakref.WeakKeyDictionary()

    def __init__(
        self,
        area: shapely.Polygon,
        obstacles: list[shapely.Polygon],
        materials: list[str] | None = None,
        exterior: str = DEFAULT_MATERIAL,
    ) -> None:
        self.regions = len(obstacles) + 1
        names = list(materials) if materials is not None else [DEFAULT_MATERIAL] * len(obstacles)
        if len(names) != len(obstacles):
            raise ValueError(f"{len(names)} materials for {len(obstacles)} obstacles")
        # Material code of each region (the outside last), for the loss and delay of a chord.
        self.region_material = np.array([code(n) for n in [*names, exterior]], dtype=np.int64)
        taken = shapely.Polygon()
        pieces, owner = [], []
        for k, ob in enumerate(obstacles):
            own = ob.intersection(area).difference(taken)
            taken = taken.union(own)
            for ring in _convex_pieces(own):
                pieces.append(ring)
                owner.append(k)
        self._obstacle = self._half_planes(pieces)
        self._obstacle_box = self._boxes(pieces)
        self._owner = np.zeros((len(pieces), self.regions))
        self._owner[np.arange(len(pieces)), owner] = 1.0
        self._owner_index = np.array(owner, dtype=np.int64)
        floor = _convex_pieces(area)
        self._floor = self._half_planes(floor)
        self._floor_box = self._boxes(floor)
        # Every obstacle one convex piece, and the floor too: no sums over pieces to order.
        self._one_piece_each = len(floor) == 1 and len(set(owner)) == len(owner)
        # Shortest paths around the material bend only at free space's reflex corners.
        free = area.difference(taken)
        self.corners = _reflex_corners(free)
        self._corner_paths = self._shortest_paths()
        # Corner reach per end point (_reach): rows (slots, 2, V), slot of each point's bytes.
        self._reach_rows = np.zeros((0, 2, len(self.corners)))
        self._reach_slot: dict[bytes, int] = {}
        self._reach_keys: list[bytes] = []  # the point held in each slot
        self._reach_next = 0

    @classmethod
    def of(cls, world: SegmentWorld) -> MaterialMap:
        """The map of ``world``, built once per world object."""
        found = cls._cache.get(world)
        if found is None:
            found = cls._cache[world] = cls(
                world.area,
                world.obstacles,
                getattr(world, "obstacle_materials", None),
                getattr(world, "exterior_material", DEFAULT_MATERIAL),
            )
        return found

    @staticmethod
    def _half_planes(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Outward normals (P, S, 2) and offsets (P, S), padded with 0ᵀx ≤ 1 (no constraint)."""
        sides = max((len(r) for r in rings), default=1)
        normal = np.zeros((len(rings), sides, 2))
        offset = np.ones((len(rings), sides))
        for i, ring in enumerate(rings):
            edge = np.roll(ring, -1, axis=0) - ring
            n = np.stack([edge[:, 1], -edge[:, 0]], axis=1)  # right of a CCW edge: outward
            normal[i, : len(ring)] = n
            offset[i, : len(ring)] = (n * ring).sum(axis=1)
        return normal, offset

    @staticmethod
    def _boxes(rings: list[np.ndarray]) -> np.ndarray:
        """(P, 4) bounding boxes (x0, y0, x1, y1) of the pieces, for the kernels' early-outs."""
        return np.array([[*r.min(axis=0), *r.max(axis=0)] for r in rings]).reshape(-1, 4)

    @staticmethod
    def _inside_fraction(a, b, planes, boxes) -> np.ndarray:
        """(M, P): the share of each segment a→b inside each convex piece (Cyrus–Beck)."""
        normal, offset = planes
        return kernels.inside_fractions(
            np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float),
            normal, offset, boxes, BOX_MARGIN_M,
        )  # fmt: skip

    def clear(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(M,) bool: the segment a→b passes through no material (chord below ``CHORD_EPS_M``):
        ``fractions(a, b).sum(axis=1) · |b − a| ≤ CHORD_EPS_M``, asked piece by piece, each
        segment only until the answer is certain."""
        a = np.ascontiguousarray(a, dtype=float).reshape(-1, 2)
        b = np.ascontiguousarray(b, dtype=float).reshape(-1, 2)
        state = kernels.material_free(
            a, b, *self._obstacle, self._obstacle_box, *self._floor, self._floor_box,
            BOX_MARGIN_M, CHORD_EPS_M,
        )  # fmt: skip
        out = state == 1
        close = np.flatnonzero(state == 2)  # within rounding of the limit: sum as numpy does
        if close.size:
            length = np.linalg.norm(b[close] - a[close], axis=-1)
            out[close] = self.fractions(a[close], b[close]).sum(axis=1) * length <= CHORD_EPS_M
        return out

    def _shortest_paths(self) -> np.ndarray:
        """(V, V) shortest free-space path lengths between corners (inf where none)."""
        v = self.corners
        i, j = np.triu_indices(len(v), k=1)
        weight = np.zeros((len(v), len(v)))
        seen = self.clear(v[i], v[j])
        weight[i[seen], j[seen]] = np.linalg.norm(v[i[seen]] - v[j[seen]], axis=1)
        return shortest_path(csr_matrix(weight), directed=False)

    def _reach(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(U, V) each: straight distance from each point to each corner it sees (inf if
        hidden), and the shortest distance onward to the point *through* each corner i,
        min_j G_ij + reach_j. Cached per point: base stations stand still for many calls."""
        points = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        raw = points.tobytes()
        keys = [raw[k : k + 16] for k in range(0, len(raw), 16)]
        slot_of = self._reach_slot
        slots = np.array([slot_of.get(key, -1) for key in keys], dtype=np.int64)
        out = np.empty((len(keys), *self._reach_rows.shape[1:]))
        hit = slots >= 0
        out[hit] = self._reach_rows[slots[hit]]
        missing = np.flatnonzero(~hit)
        if missing.size:
            v = self.corners
            new = points[missing]
            reach, state = kernels.corner_sight(
                new, v, *self._obstacle, self._obstacle_box, *self._floor, self._floor_box,
                BOX_MARGIN_M, CHORD_EPS_M,
            )  # fmt: skip
            u, j = np.nonzero(state == 2)  # within rounding of the limit: as clear() decides
            if u.size:
                seen = self.clear(new[u], v[j])
                reach[u[seen], j[seen]] = np.linalg.norm(v[j[seen]] - new[u[seen]], axis=1)
            rows = np.stack([reach, kernels.through_corners(self._corner_paths, reach)], axis=1)
            out[missing] = rows
            self._keep_reach([keys[i] for i in missing.tolist()], rows)
        return out[:, 0], out[:, 1]

    def _keep_reach(self, keys: list[bytes], rows: np.ndarray) -> None:
        """Cache ``rows`` (n, 2, V) under ``keys``, overwriting the oldest once
        ``REACH_CACHE_POINTS`` are kept (a ring of slots)."""
        keys, rows = keys[-REACH_CACHE_POINTS:], rows[-REACH_CACHE_POINTS:]
        start = self._reach_next
        slots = (start + np.arange(len(keys))) % REACH_CACHE_POINTS
        self._reach_next = int(slots[-1]) + 1
        store, need = self._reach_rows, int(slots.max()) + 1
        if need > len(store):  # grow by doubling, up to the cap
            size = min(REACH_CACHE_POINTS, max(need, 2 * len(store)))
            grown = np.empty((size, *store.shape[1:]))
            grown[: len(store)] = store
            self._reach_rows = store = grown
            self._reach_keys += [b""] * (size - len(self._reach_keys))
        store[slots] = rows
        slot_of, owner = self._reach_slot, self._reach_keys
        for s, key in zip(slots.tolist(), keys, strict=True):
            old = owner[s]
            if slot_of.get(old) == s:
                del slot_of[old]
            owner[s] = key
            slot_of[key] = s

    def detour(self, a: np.ndarray, b: np.ndarray, blocked: np.ndarray | None = None) -> np.ndarray:
        """(M,) length of the shortest path a→b through free space (floor plane), inf if none.

        The visibility-graph shortest path: straight where a sees b, else a → corner … corner →
        b, min over the corners each end sees of |a − v_i| + G_ij + |v_j − b|. ``blocked``
        (M,) bool, if known, says which segments pass through material.
        """
        a = np.asarray(a, dtype=float).reshape(-1, 2)
        b = np.asarray(b, dtype=float).reshape(-1, 2)
        out = np.linalg.norm(b - a, axis=1)
        blocked = np.flatnonzero(~self.clear(a, b) if blocked is None else blocked)
        if not blocked.size:
            return out
        if not len(self.corners):
            out[blocked] = np.inf
            return out
        ends, index = _unique_points(np.concatenate([a[blocked], b[blocked]]))
        reach, via = self._reach(ends)  # via[u, i] = min_j G_ij + |v_j − end_u|
        ia, ib = index[: blocked.size], index[blocked.size :]
        out[blocked] = kernels.shortest_detours(reach, ia, via, ib)
        return out

    def fractions(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(M, R): the share of each floor-plane segment a→b (M, 2 each) inside each region."""
        a = np.ascontiguousarray(a, dtype=float).reshape(-1, 2)
        b = np.ascontiguousarray(b, dtype=float).reshape(-1, 2)
        if self._one_piece_each:  # the same numbers in one pass
            return kernels.region_fractions(
                a, b, *self._obstacle, self._obstacle_box, self._owner_index, self.regions,
                *self._floor, self._floor_box, BOX_MARGIN_M,
            )  # fmt: skip
        out = self._inside_fraction(a, b, self._obstacle, self._obstacle_box) @ self._owner
        inside_floor = self._inside_fraction(a, b, self._floor, self._floor_box).sum(axis=1)
        out[:, -1] = np.clip(1.0 - inside_floor, 0.0, 1.0)
        return out


@dataclass(frozen=True)
class LinkGeometry:
    """True length (...,) of each link, its chord (..., R) through each region and the length
    (...,) of the shortest path around the material (= distance in LOS, inf if none), m."""

    distance_m: np.ndarray
    chord_m: np.ndarray
    detour_m: np.ndarray
    material: np.ndarray | None = None  # (R,) material code of each region; None: concrete

    @property
    def shape(self) -> tuple[int, ...]:
        return self.distance_m.shape

    @property
    def region_material(self) -> np.ndarray:
        """(R,) code (index in ``materials.MATERIAL_NAMES``) of each region's material."""
        if self.material is None:
            return np.full(self.chord_m.shape[-1], CONCRETE, dtype=np.int64)
        return self.material

    def __getitem__(self, index: object) -> LinkGeometry:
        """The links selected by ``index`` on the leading axes."""
        return LinkGeometry(
            self.distance_m[index], self.chord_m[index], self.detour_m[index], self.material
        )

    @property
    def crossed(self) -> np.ndarray:
        """(..., R) bool: the link passes through region k."""
        return self.chord_m > CHORD_EPS_M

    @property
    def obstacles_crossed(self) -> np.ndarray:
        """Number of regions each link passes through."""
        return self.crossed.sum(axis=-1)

    @property
    def nlos(self) -> np.ndarray:
        return self.crossed.any(axis=-1)

    @property
    def material_m(self) -> np.ndarray:
        """Total length of material on each link, m."""
        return np.where(self.crossed, self.chord_m, 0.0).sum(axis=-1)


def _points(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    a_arr, b_arr = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    if a_arr.shape[-1] not in (2, 3):
        raise ValueError(f"points must be (..., 2) or (..., 3), got shape {a_arr.shape}")
    shape = a_arr.shape[:-1]
    flat_a = a_arr.reshape(-1, a_arr.shape[-1])
    flat_b = b_arr.reshape(-1, b_arr.shape[-1])
    if not (np.isfinite(flat_a).all() and np.isfinite(flat_b).all()):
        raise ValueError("segment end points must be finite")
    return flat_a, flat_b, shape


def link_geometry(world: SegmentWorld, a: np.ndarray, b: np.ndarray) -> LinkGeometry:
    """Distances and chords of the segments a→b, points (..., 2) or (..., 3) broadcast together.

    Regions are tested in the floor plane; lengths use every coordinate given (a chord of a
    sloping 3-D link is its floor-plane share times the 3-D length).
    """
    flat_a, flat_b, shape = _points(a, b)
    distance = np.linalg.norm(flat_b - flat_a, axis=1)
    materials = MaterialMap.of(world)
    share = materials.fractions(flat_a[:, :2], flat_b[:, :2])
    chord = share * distance[:, None]
    blocked = (chord > CHORD_EPS_M).any(axis=1)
    around = materials.detour(flat_a[:, :2], flat_b[:, :2], blocked)
    rise = flat_b[:, 2:] - flat_a[:, 2:]  # empty in 2-D
    detour = np.where(blocked, np.sqrt(around**2 + (rise**2).sum(axis=1)), distance)
    return LinkGeometry(
        distance.reshape(shape),
        chord.reshape(*shape, chord.shape[-1]),
        detour.reshape(shape),
        materials.region_material,
    )


# ----- measurements ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RangeMeasurements:
    """One entry per segment a_i→b_i (any leading shape, all arrays alike).

    ``dis_m`` is NaN where no range was measured (dropout or beyond range); the RSSI fields
    are NaN there too, as a module reports nothing for a lost exchange. ``nlos`` is the
    ground truth (the segment passes through material), for simulation and evaluation.
    """

    dis_m: np.ndarray
    fp_rssi_dbm: np.ndarray
    rx_rssi_dbm: np.ndarray
    nlos: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """Where a range was measured."""
        return np.isfinite(self.dis_m)

    @property
    def nlos_hint(self) -> np.ndarray:
        """What the receiver can tell: rx − fp > 6 dB (False where nothing was measured)."""
        with np.errstate(invalid="ignore"):
            return (self.rx_rssi_dbm - self.fp_rssi_dbm) > NLOS_HINT_DB


def _sum_per_link(values: np.ndarray, link: np.ndarray, links: int) -> np.ndarray:
    """(T, links): the entries (T, E) summed per link; ``link`` (E,) is sorted ascending."""
    out = np.zeros((values.shape[0], links))
    if link.size:
        first = np.flatnonzero(np.concatenate(([True], link[1:] != link[:-1])))
        out[:, link[first]] = np.add.reduceat(values, first, axis=1)
    return out


@dataclass(frozen=True)
class UwbErrorModel:
    """DW1000-class TWR ranging: LOS noise and multipath, material delay and detection bias in
    NLOS, an NLOS hint that is wrong as often as on hardware, and a receiver that loses links.

    The defaults are the realistic model; ``UwbErrorModel.ideal()`` is the paper's premise (every
    obstacle concrete, the hint always right, no LOS bias, no decoding limit). See the module
    docstring for the equations and ``docs/error_model.md`` for every default and its source.
    """

    los_sigma_m: float = 0.1
    max_range_m: float = 40.0
    dropout_probability: float = 0.0
    permittivity_min: float = 5.0
    permittivity_max: float = 9.0
    detection_bias_mean_m: float = 0.5
    detour_bias_mean_m: float = 1.0
    tx_power_dbm: float = -14.3
    center_frequency_hz: float = 6.4896e9
    path_loss_exponent: float = 2.0
    obstacle_loss_db: float = 10.0
    shadowing_sigma_db: float = 1.0
    los_fp_gap_db: float = 2.5
    los_fp_gap_sigma_db: float = 1.5
    nlos_fp_gap_per_obstacle_db: float = 4.0
    sensitivity_dbm: float = -106.0
    # ----- the realistic sources (each off in ``ideal()``) -----
    range_sigma_per_m: float = 0.002  # σ_i² = σ² + (k·d_i)²: SNR falls with range
    los_bias_mean_m: float = 0.05  # LOS: unresolved multipath delays the leading edge
    multipath_probability: float = 0.1  # LOS link with a strong multipath component
    multipath_gap_mean_db: float = 5.0  # … raises rx − fp by Exp(this)
    multipath_bias_mean_m: float = 0.3  # … and delays the range by Exp(this)
    los_gap_max_db: float = math.inf  # ideal: 5.5, so a LOS gap never reads > 6 dB
    nlos_gap_min_db: float = 0.0  # ideal: 6.5, so an NLOS gap always reads > 6 dB
    nlos_gap_offset_db: float = 4.0  # δ: first-path excess per region before the Exp(μ) part
    thin_material_loss_db: float = 20.0  # A_ref: a region losing less acts as a fraction A/A_ref
    decode_sensitivity_dbm: float = -106.0  # no packet below this total level
    rssi_step_db: float = 0.5  # NLink carries RSSI in 0.5 dB steps
    packet_rssi_sigma_db: float = 0.5  # a held channel's levels still jitter packet to packet
    material_override: str | None = None  # ideal: "concrete", whatever the scenario says

    IDEAL: ClassVar[dict[str, object]] = {
        "range_sigma_per_m": 0.0,
        "los_bias_mean_m": 0.0,
        "multipath_probability": 0.0,
        "los_gap_max_db": LOS_MAX_GAP_DB,
        "nlos_gap_min_db": NLOS_MIN_GAP_DB,
        "nlos_gap_offset_db": 0.0,
        "thin_material_loss_db": 0.0,
        "decode_sensitivity_dbm": -math.inf,
        "rssi_step_db": 0.0,
        "packet_rssi_sigma_db": 0.0,
        "material_override": "concrete",
    }

    def __post_init__(self) -> None:
        checks = {
            "los_sigma_m": self.los_sigma_m >= 0,
            "max_range_m": self.max_range_m > 0,
            "dropout_probability": 0 <= self.dropout_probability <= 1,
            "permittivity_min": self.permittivity_min >= 1,
            "permittivity_max": self.permittivity_max >= self.permittivity_min,
            "detection_bias_mean_m": self.detection_bias_mean_m >= 0,
            "detour_bias_mean_m": self.detour_bias_mean_m >= 0,
            "center_frequency_hz": self.center_frequency_hz > 0,
            "path_loss_exponent": self.path_loss_exponent > 0,
            "obstacle_loss_db": self.obstacle_loss_db >= 0,
            "shadowing_sigma_db": self.shadowing_sigma_db >= 0,
            "los_fp_gap_sigma_db": self.los_fp_gap_sigma_db >= 0,
            "nlos_fp_gap_per_obstacle_db": self.nlos_fp_gap_per_obstacle_db >= 0,
            "range_sigma_per_m": self.range_sigma_per_m >= 0,
            "los_bias_mean_m": self.los_bias_mean_m >= 0,
            "multipath_probability": 0 <= self.multipath_probability <= 1,
            "multipath_gap_mean_db": self.multipath_gap_mean_db >= 0,
            "multipath_bias_mean_m": self.multipath_bias_mean_m >= 0,
            "nlos_gap_min_db": self.nlos_gap_min_db >= 0,
            "nlos_gap_offset_db": self.nlos_gap_offset_db >= 0,
            "thin_material_loss_db": self.thin_material_loss_db >= 0,
            "rssi_step_db": self.rssi_step_db >= 0,
            "packet_rssi_sigma_db": self.packet_rssi_sigma_db >= 0,
        }
        bad = [
            name for name, ok in checks.items() if not (ok and math.isfinite(getattr(self, name)))
        ]
        for name in ("sensitivity_dbm", "decode_sensitivity_dbm"):
            value = getattr(self, name)
            if math.isnan(value) or value == math.inf:
                bad.append(name)  # −inf is allowed: an ideal receiver
        if math.isnan(self.los_gap_max_db) or self.los_gap_max_db < 0:
            bad.append("los_gap_max_db")  # +inf allowed: unclipped
        if self.material_override is not None and self.material_override not in MATERIAL_NAMES:
            bad.append("material_override")
        if bad:
            raise ValueError(
                f"UwbErrorModel: invalid {', '.join(f'{n}={getattr(self, n)!r}' for n in bad)}"
            )

    # ----- construction --------------------------------------------------------------------
    @classmethod
    def ideal(cls, **overrides: object) -> UwbErrorModel:
        """The paper's premise, today's figures: ``IDEAL`` over the defaults, then ``overrides``."""
        return cls(**{**cls.IDEAL, **overrides})

    @property
    def is_ideal(self) -> bool:
        """Every realistic source is off (``IDEAL``'s values)."""
        return all(getattr(self, k) == v for k, v in self.IDEAL.items())

    @classmethod
    def for_world(
        cls, world: object, ideal: bool | None = None, **overrides: object
    ) -> UwbErrorModel:
        """The model of a scenario: its ``uwb`` block's range limit and ``ideal`` switch.

        ``ideal`` (e.g. a ``--ideal`` flag) overrides the scenario's switch when not None.
        """
        uwb = getattr(getattr(world, "spec", None), "uwb", None)
        if ideal is None:
            ideal = bool(getattr(uwb, "ideal", False))
        if uwb is not None:
            overrides = {"max_range_m": uwb.max_range_m, **overrides}
        return cls.ideal(**overrides) if ideal else cls(**overrides)

    # ----- per-region material properties --------------------------------------------------
    def region_properties(self, links: LinkGeometry) -> dict[str, np.ndarray]:
        """(R,) per region: εr scale (εr'/εr'_concrete), attenuation rate dB/m, interface loss
        dB (ITU-R P.2040-2, ``sim_vehicle.materials``), with ``material_override`` applied."""
        codes = links.region_material
        if self.material_override is not None:
            codes = np.full_like(codes, code(self.material_override))
        t = _material_table(self.center_frequency_hz)
        return {
            "permittivity_scale": t["permittivity"][codes] / t["permittivity"][CONCRETE],
            "attenuation_db_m": t["attenuation_db_m"][codes],
            "interface_loss_db": t["interface_loss_db"][codes],
        }

    def region_loss_db(self, links: LinkGeometry) -> np.ndarray:
        """(..., R) penetration loss A_k = α_k·L_k + 2·T_k of each region crossed (0 elsewhere)."""
        p = self.region_properties(links)
        crossed = links.crossed
        with np.errstate(invalid="ignore"):
            loss = p["attenuation_db_m"] * links.chord_m + 2.0 * p["interface_loss_db"]
        return np.where(crossed, loss, 0.0)

    def thin_share(self, loss_db: np.ndarray) -> np.ndarray:
        """s_k = min(1, A_k/A_ref): how much of a full obstacle a region of loss A_k acts as on
        the total level, the first-path gap and the detection bias (1 in the ideal model)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.minimum(1.0, np.asarray(loss_db) / self.thin_material_loss_db)

    # ----- means (for tables and tests) ----------------------------------------------------
    @property
    def reference_loss_db(self) -> float:
        """Free-space path loss at d0 = 1 m, 20·log10(4π·f_c·d0/c)."""
        return 20.0 * math.log10(4.0 * math.pi * self.center_frequency_hz / SPEED_OF_LIGHT_M_S)

    @property
    def mean_delay_factor(self) -> float:
        """E[√εr − 1] for εr ~ U(εr_min, εr_max) (concrete): the mean excess per metre."""
        return self._delay_factor(1.0)

    def _delay_factor(self, scale: float | np.ndarray) -> float | np.ndarray:
        """E[√(s·εr) − 1] = √s·E[√εr] − 1 for εr ~ U(εr_min, εr_max)."""
        lo, hi = self.permittivity_min, self.permittivity_max
        span = hi - lo
        root = math.sqrt(lo) if span < 1e-12 else (2.0 / 3.0) * (hi**1.5 - lo**1.5) / span
        return np.sqrt(scale) * root - 1.0

    def mean_rx_power_dbm(self, distance_m: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """Mean total received power P_tx − PL(d) − n·L_obs, dBm (n may be fractional: Σ s_k)."""
        d = np.maximum(np.asarray(distance_m, dtype=float), 1.0)
        return (
            self.tx_power_dbm
            - self.reference_loss_db
            - 10.0 * self.path_loss_exponent * np.log10(d)
            - self.obstacle_loss_db * np.asarray(obstacles, dtype=float)
        )

    def range_sigma_m(self, distance_m: np.ndarray) -> np.ndarray:
        """σ_i = √(σ² + (k·d_i)²), m."""
        d = np.asarray(distance_m, dtype=float)
        return np.sqrt(self.los_sigma_m**2 + (self.range_sigma_per_m * d) ** 2)

    def mean_bias_m(self, links: LinkGeometry) -> np.ndarray:
        """E[dis − d] of each link when its direct path is detected: Σ_k L_k·E[√εr_k − 1] +
        μ_fp·Σ_k s_k through material; μ_LOS + p_mp·μ_mp in LOS."""
        p = self.region_properties(links)
        crossed = links.crossed
        factor = self._delay_factor(p["permittivity_scale"])
        share = self.thin_share(self.region_loss_db(links))
        through = np.where(crossed, links.chord_m * factor + self.detection_bias_mean_m * share, 0)
        return np.where(links.nlos, through.sum(axis=-1), self.mean_los_bias_m)

    @property
    def mean_los_bias_m(self) -> float:
        """E[dis − d] of a LOS link, μ_LOS + p_mp·μ_mp: what an antenna-delay calibration in
        LOS (Decawave APS014) measures and takes off every range."""
        return self.los_bias_mean_m + self.multipath_probability * self.multipath_bias_mean_m

    def penetration_loss_db(self, links: LinkGeometry) -> np.ndarray:
        """Attenuation of the direct path through the material, Σ_k A_k dB (module docstring)."""
        return self.region_loss_db(links).sum(axis=-1)

    def direct_path_detectable(self, links: LinkGeometry) -> np.ndarray:
        """Whether the direct path, through the material, clears the receiver's sensitivity.

        Its penetration loss must fit in the margin P_LOS(d) − sensitivity (always in LOS; the
        range limit is ``max_range_m``'s job). With ``sensitivity_dbm = −inf`` it always does.
        """
        margin = self.mean_rx_power_dbm(links.distance_m, 0) - self.sensitivity_dbm
        loss = self.penetration_loss_db(links)
        return np.isfinite(loss) & (loss <= np.maximum(margin, 0.0))  # metal: never

    # ----- draws ---------------------------------------------------------------------------
    def sample(
        self, links: LinkGeometry, rng: np.random.Generator, size: tuple[int, ...] = ()
    ) -> RangeMeasurements:
        """Draw ``size`` independent trials of every link: arrays of shape size + links.shape."""
        size = tuple(size)
        trials = math.prod(size)
        shape = links.shape
        m = math.prod(shape)
        chord = links.chord_m.reshape(m, links.chord_m.shape[-1])
        distance = links.distance_m.reshape(m)
        link, region = np.nonzero(chord > CHORD_EPS_M)
        length = chord[link, region]
        crossed = np.bincount(link, minlength=m)
        nlos = crossed > 0
        props = self.region_properties(links)
        scale = props["permittivity_scale"][region]
        with np.errstate(invalid="ignore"):  # metal: ∞·L
            loss = (
                props["attenuation_db_m"][region] * length
                + 2.0 * props["interface_loss_db"][region]
            )
        share = self.thin_share(loss)  # (E,) s_k of each region crossed
        total_loss = _sum_per_link(loss[None], link, m)[0]
        margin = self.mean_rx_power_dbm(distance, 0) - self.sensitivity_dbm
        penetrates = np.isfinite(total_loss) & (total_loss <= np.maximum(margin, 0.0))

        # Range: Gaussian noise plus the excess of the first path detected. Through the
        # material: per region crossed its delay and a detection bias; around it: the detour.
        eps_r = rng.uniform(self.permittivity_min, self.permittivity_max, (trials, link.size))
        detection = rng.exponential(self.detection_bias_mean_m, (trials, link.size)) * share
        through = _sum_per_link(length * (np.sqrt(eps_r * scale) - 1.0) + detection, link, m)
        detour = links.detour_m.reshape(m)
        around = (detour - distance) + rng.exponential(self.detour_bias_mean_m, (trials, m))
        bias = np.where(penetrates, through, around)
        noise = rng.normal(0.0, self.range_sigma_m(distance), (trials, m))

        # Power levels: link budget, then the first-path gap that carries the NLOS hint.
        weight = _sum_per_link(share[None], link, m)[0]  # Σ_k s_k: obstacles' worth
        rx = self.mean_rx_power_dbm(distance, weight) + rng.normal(
            0.0, self.shadowing_sigma_db, (trials, m)
        )
        los_gap = rng.normal(self.los_fp_gap_db, self.los_fp_gap_sigma_db, (trials, m))
        extra = rng.exponential(self.nlos_fp_gap_per_obstacle_db, (trials, link.size))
        extra = (self.nlos_gap_offset_db + extra) * share
        dropout = rng.random((trials, m)) < self.dropout_probability
        # LOS multipath, drawn last and only where its parameters are non-zero: the ideal
        # model then consumes the generator exactly as the model before these sources did.
        los_bias = np.zeros((trials, m))
        if self.los_bias_mean_m > 0:
            los_bias += rng.exponential(self.los_bias_mean_m, (trials, m))
        if self.multipath_probability > 0:
            strong = np.flatnonzero(rng.random(trials * m) < self.multipath_probability)
            los_bias.reshape(-1)[strong] += rng.exponential(self.multipath_bias_mean_m, strong.size)
            los_gap.reshape(-1)[strong] += rng.exponential(self.multipath_gap_mean_db, strong.size)
        los_gap = np.clip(los_gap, 0.0, self.los_gap_max_db)
        nlos_gap = los_gap + self.nlos_gap_min_db + _sum_per_link(extra, link, m)
        fp = rx - np.where(nlos, nlos_gap, los_gap)
        with np.errstate(invalid="ignore"):
            dis = np.maximum(distance + noise + np.where(nlos, bias, los_bias), 0.0)

        unreachable = (distance > self.max_range_m) | (~penetrates & ~np.isfinite(detour))
        lost = unreachable | dropout | (rx < self.decode_sensitivity_dbm)
        rx, fp = _quantise(rx, self.rssi_step_db), _quantise(fp, self.rssi_step_db)
        dis[lost] = np.nan
        rx[lost] = np.nan
        fp[lost] = np.nan
        out_shape = size + shape
        return RangeMeasurements(
            dis_m=dis.reshape(out_shape),
            fp_rssi_dbm=fp.reshape(out_shape),
            rx_rssi_dbm=rx.reshape(out_shape),
            nlos=np.broadcast_to(nlos.reshape(shape), out_shape).copy(),
        )

    def measure(
        self, world: SegmentWorld, a: np.ndarray, b: np.ndarray, rng: np.random.Generator
    ) -> RangeMeasurements:
        """Simulate one ranging exchange per segment a_i→b_i.

        ``a`` and ``b`` are (..., 2) or (..., 3) points in the scenario frame (m), broadcast
        against each other; obstacles are tested in the floor plane, distance uses every
        coordinate given. Returns arrays of the broadcast leading shape.
        """
        return self.sample(link_geometry(world, a, b), rng)


def _quantise(values: np.ndarray, step: float) -> np.ndarray:
    """Round to ``step`` (a radio's report resolution); unchanged when ``step`` is 0."""
    if step <= 0:
        return values
    return np.round(values / step) * step


_TABLES: dict[float, dict[str, np.ndarray]] = {}


def _material_table(frequency_hz: float) -> dict[str, np.ndarray]:
    """``materials.table`` at ``frequency_hz``, computed once per frequency."""
    found = _TABLES.get(frequency_hz)
    if found is None:
        found = _TABLES[frequency_hz] = table(frequency_hz)
    return found


# ----- links held while their ends stay put ---------------------------------------------------
HOLD_CELL_M = 0.25  # a link keeps its channel while both ends stay in one cell this size
HOLD_MEMORY_S = 10.0  # a channel unused this long is forgotten
_MIX = np.array(
    [0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB, 0xD6E8FEB86659FD93,
     0xA0761D6478BD642F, 0xE7037ED1A0B428DB, 0x8EBC6AF09C88C6E3, 0x589965CC75374CC3],
    dtype=np.uint64,
)  # fmt: skip


class HeldLinks:
    """Each link's channel held while its two ends stay put, fresh noise per packet.

    :meth:`UwbErrorModel.sample` draws every trial afresh: an ensemble of links. A real link
    between two modules that do not move keeps its channel (the wall's material delay, the
    first path the receiver locks onto, its multipath, its first-path gap and so its NLOS
    hint) from one packet to the next; only the leading-edge noise and the levels' small
    jitter change. Averaging repeated ranges of a landed pair then removes the noise but not
    the excess, as on hardware. A link is held while both ends stay in the same
    ``HOLD_CELL_M`` cell (a moving node gets a new channel every quarter metre or so, the
    scale on which the multipath geometry changes) and forgotten after ``HOLD_MEMORY_S``
    unused. Per packet on top of the held channel: N(0, σ(d)²) on the range at the packet's
    own distance d, N(0, ``packet_rssi_sigma_db``²) on each level, the dropout draw.
    """

    def __init__(self, model: UwbErrorModel) -> None:
        self.model = model
        # The held part: no noise, no jitter, no per-packet loss, levels not yet quantised.
        self.channel = dataclasses.replace(
            model, los_sigma_m=0.0, range_sigma_per_m=0.0, dropout_probability=0.0,
            rssi_step_db=0.0,
        )  # fmt: skip
        self.keys = np.zeros(0, dtype=np.uint64)
        self.excess = np.zeros(0)  # range − distance when drawn, m (NaN: lost)
        self.fp = np.zeros(0)
        self.rx = np.zeros(0)
        self.nlos = np.zeros(0, dtype=bool)
        self.used = np.zeros(0)
        self._region_code = np.zeros(0)

    def __len__(self) -> int:
        return len(self.keys)

    def _keys(
        self, world: SegmentWorld, id_a: np.ndarray, id_b: np.ndarray, a: np.ndarray, b: np.ndarray
    ):
        swap = id_a > id_b
        lo, hi = np.where(swap, id_b, id_a), np.where(swap, id_a, id_b)
        first = np.where(swap[:, None], b, a)
        second = np.where(swap[:, None], a, b)
        cells = np.floor(np.hstack([first, second]) / HOLD_CELL_M).astype(np.int64) + (1 << 31)
        # Which regions the link crosses now: a node stepping out of a wall's shadow within a
        # cell is a new channel (a LOS link must not keep an NLOS excess).
        share = MaterialMap.of(world).fractions(first[:, :2], second[:, :2])
        crossed = share * np.linalg.norm(second - first, axis=1)[:, None] > CHORD_EPS_M
        if len(self._region_code) != crossed.shape[1]:  # a fixed random code per region
            self._region_code = np.random.default_rng(0).random(crossed.shape[1])
        shadow = (crossed @ self._region_code * 2.0**52).astype(np.int64)
        parts = np.column_stack([lo, hi, cells, shadow]).astype(np.uint64)
        with np.errstate(over="ignore"):
            key = np.zeros(len(parts), dtype=np.uint64)
            for k in range(parts.shape[1]):
                key = (key ^ (parts[:, k] * _MIX[k % len(_MIX)])) * _MIX[(k + 3) % len(_MIX)]
                key ^= key >> np.uint64(31)
        return key, first, second

    def measure(
        self,
        world: SegmentWorld,
        id_a: np.ndarray,
        id_b: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        t: float,
        rng: np.random.Generator,
    ) -> RangeMeasurements:
        """One packet on each link id_a→id_b between points ``a``, ``b`` (L, 3) at time ``t``."""
        key, first, second = self._keys(world, id_a, id_b, a, b)
        new, where = np.unique(key, return_index=True)
        known = np.searchsorted(self.keys, new)
        seen = known < len(self.keys)
        seen[seen] = self.keys[known[seen]] == new[seen]
        if not seen.all():  # new channels: one noise-free draw each, then kept sorted
            rows = where[~seen]
            held = self.channel.measure(world, first[rows], second[rows], rng)
            drawn = np.linalg.norm(first[rows] - second[rows], axis=1)
            order = np.argsort(np.concatenate([self.keys, new[~seen]]), kind="stable")
            for name, values in (
                ("keys", new[~seen]),
                ("excess", np.asarray(held.dis_m, dtype=float) - drawn),
                ("fp", np.asarray(held.fp_rssi_dbm, dtype=float)),
                ("rx", np.asarray(held.rx_rssi_dbm, dtype=float)),
                ("nlos", np.asarray(held.nlos, dtype=bool)),
                ("used", np.full(int((~seen).sum()), t)),
            ):
                setattr(self, name, np.concatenate([getattr(self, name), values])[order])
        row = np.searchsorted(self.keys, key)
        self.used[row] = t
        stale = t - self.used > HOLD_MEMORY_S
        if stale.any():
            for name in ("keys", "excess", "fp", "rx", "nlos", "used"):
                setattr(self, name, getattr(self, name)[~stale])
            row = np.searchsorted(self.keys, key)
        m = self.model
        distance = np.linalg.norm(a - b, axis=1)
        dis = np.maximum(
            distance + self.excess[row] + rng.normal(0.0, m.range_sigma_m(distance)), 0.0
        )
        jitter = m.packet_rssi_sigma_db
        rx = self.rx[row] + rng.normal(0.0, jitter, len(row)) if jitter else self.rx[row]
        fp = self.fp[row] + rng.normal(0.0, jitter, len(row)) if jitter else self.fp[row]
        rx, fp = _quantise(rx, m.rssi_step_db), _quantise(fp, m.rssi_step_db)
        lost = ~np.isfinite(dis)
        if m.dropout_probability > 0:
            lost |= rng.random(len(row)) < m.dropout_probability
        dis[lost] = np.nan
        rx[lost] = np.nan
        fp[lost] = np.nan
        return RangeMeasurements(dis_m=dis, fp_rssi_dbm=fp, rx_rssi_dbm=rx, nlos=self.nlos[row])
