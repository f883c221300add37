"""The three procedures and the zero-shot shifts, as data.

Every randomised quantity of the simulator has its range here, in one place, so the docs can
quote them and a shift changes numbers, not code. Lengths are millimetres,
angles degrees, times seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

PROCEDURES = ("ureteroscopy", "esophagoscopy", "ercp")

# Endoscope-v1's canonical viewpoint: the anatomy lies the way a patient lies and the scope starts
# the way a clinician holds it. World x runs along the lumen's entry; ANTERIOR is the patient's
# front, MEDIAL the side the duodenum's papilla faces. Each jitter is the half-width (degrees) of a
# uniform natural variation.
VIEWPOINTS = ("random", "canonical")  # Endoscope-v0, Endoscope-v1
ANTERIOR = (0.0, 0.0, 1.0)
MEDIAL = (0.0, -1.0, 0.0)
CANONICAL_UP_JITTER_DEG = 3.0  # the camera's up about ANTERIOR at the start
CALYX_AZIMUTH_JITTER_DEG = 15.0  # each calyx's mouth about its canonical direction (upper: ANTERIOR)
PAPILLA_AZIMUTH_JITTER_DEG = 20.0  # the major papilla about MEDIAL
SHIFTS = ("reflectance", "geometry", "texture", "target_shape", "target_size", "target_color")

Range = tuple[float, float]


@dataclass(frozen=True)
class Appearance:
    """Mucosa and target look. Kept apart from geometry so appearance shifts only touch this."""

    mucosa_rgb: tuple[Range, Range, Range]  # base colour range per channel, 0..1
    vessel_rgb: tuple[float, float, float]
    specular: Range  # MuJoCo material specular
    shininess: Range
    texture_kind: str = "mottled"  # "mottled" (training) or "striped" (texture shift)
    texture_scale: Range = (6.0, 10.0)  # texture repeats around the circumference
    target_rgb: tuple[float, float, float] = (0.8, 0.7, 0.3)
    target_shape: str = "ellipsoid"  # ellipsoid | box | cylinder
    target_size_scale: Range = (0.85, 1.15)


@dataclass(frozen=True)
class ProcedureSpec:
    """Anatomy ranges for one procedure. See `anatomy.build_lumen` for how each is used."""

    name: str
    instruction: str  # "{where}" is filled with the instructed target's description
    antechamber_radius: Range  # bladder / pharynx / stomach the scope starts in
    orifice_radius: Range  # entrance: ureteral orifice / upper sphincter / pylorus
    lumen_radius: Range  # ureter / esophagus / duodenum
    lumen_length: Range
    bend_amplitude: Range  # lateral excursion of the centreline over the lumen
    bend_waves: Range  # number of bends along the lumen
    end_radius: Range  # renal pelvis / gastro-oesophageal junction / distal duodenum
    branches: tuple[str, ...]  # names of side branches (calyces, diverticulum); () if none
    branch_radius: Range
    branch_length: Range
    branch_angle: Range  # angle between branch and lumen axis
    target_size: Range  # stone / lesion / papilla size (radius-like)
    scope_radius: float  # distal tip radius (mm)
    # Tissue deformation (item 7): radius pulsation and centreline displacement.
    peristalsis_amplitude: Range  # fraction of the radius
    peristalsis_wavelength: Range  # mm
    peristalsis_period: Range  # s
    breathing_amplitude: Range  # mm
    breathing_period: Range  # s
    appearance: Appearance
    max_steps: int = 300
    insertion_mm_per_step: float = 2.5
    target_in_branch: bool = False  # the target lies in one of `branches`, named by the instruction

    @property
    def largest_target_mm(self) -> float:
        """The largest target size this procedure draws (size range x appearance scale)."""
        return self.target_size[1] * self.appearance.target_size_scale[1]


_MUCOSA_PINK = ((0.72, 0.86), (0.38, 0.50), (0.34, 0.46))

SPECS: dict[str, ProcedureSpec] = {
    "ureteroscopy": ProcedureSpec(
        name="ureteroscopy",
        instruction="Navigate the ureteroscope up the ureter into the renal pelvis and reach the kidney stone in the {where} calyx.",
        antechamber_radius=(13.0, 17.0),
        orifice_radius=(2.6, 3.0),
        lumen_radius=(3.0, 3.6),
        lumen_length=(70.0, 95.0),
        bend_amplitude=(6.0, 11.0),
        bend_waves=(1.0, 2.0),
        end_radius=(9.0, 11.0),
        branches=("upper", "middle", "lower"),
        branch_radius=(3.8, 4.6),
        branch_length=(12.0, 16.0),
        branch_angle=(32.0, 48.0),
        target_size=(1.6, 2.2),
        scope_radius=1.05,
        peristalsis_amplitude=(0.04, 0.10),
        peristalsis_wavelength=(25.0, 40.0),
        peristalsis_period=(3.0, 5.0),
        breathing_amplitude=(1.0, 2.5),
        breathing_period=(3.5, 5.0),
        appearance=Appearance(
            mucosa_rgb=((0.78, 0.90), (0.52, 0.62), (0.48, 0.58)),
            vessel_rgb=(0.55, 0.12, 0.12),
            specular=(0.35, 0.55),
            shininess=(0.5, 0.8),
            target_rgb=(0.82, 0.70, 0.32),
        ),
        max_steps=360,
        target_in_branch=True,
    ),
    "esophagoscopy": ProcedureSpec(
        name="esophagoscopy",
        instruction="Pass the upper esophageal sphincter, advance down the esophagus and centre the {where} lesion.",
        antechamber_radius=(12.0, 15.0),
        orifice_radius=(3.6, 4.4),
        lumen_radius=(7.0, 8.5),
        lumen_length=(95.0, 125.0),
        bend_amplitude=(8.0, 14.0),
        bend_waves=(1.0, 2.0),
        end_radius=(6.0, 7.5),
        branches=(),
        branch_radius=(0.0, 0.0),
        branch_length=(0.0, 0.0),
        branch_angle=(0.0, 0.0),
        target_size=(2.4, 3.2),
        scope_radius=1.9,
        peristalsis_amplitude=(0.08, 0.18),
        peristalsis_wavelength=(30.0, 50.0),
        peristalsis_period=(2.5, 4.0),
        breathing_amplitude=(1.0, 2.0),
        breathing_period=(3.5, 5.0),
        appearance=Appearance(
            mucosa_rgb=_MUCOSA_PINK,
            vessel_rgb=(0.50, 0.10, 0.14),
            specular=(0.40, 0.60),
            shininess=(0.6, 0.9),
            target_rgb=(0.62, 0.16, 0.16),
        ),
        max_steps=320,
        insertion_mm_per_step=3.0,
    ),
    "ercp": ProcedureSpec(
        name="ercp",
        instruction="Pass the pylorus, follow the duodenum around the flexure and centre the {where} papilla.",
        antechamber_radius=(16.0, 20.0),
        orifice_radius=(4.0, 5.0),
        lumen_radius=(8.0, 9.5),
        lumen_length=(85.0, 110.0),
        bend_amplitude=(14.0, 22.0),
        bend_waves=(0.8, 1.2),
        end_radius=(7.0, 8.5),
        branches=("diverticulum",),
        branch_radius=(3.5, 4.5),
        branch_length=(7.0, 10.0),
        branch_angle=(60.0, 85.0),
        target_size=(2.6, 3.4),
        scope_radius=2.1,
        peristalsis_amplitude=(0.06, 0.14),
        peristalsis_wavelength=(30.0, 45.0),
        peristalsis_period=(3.0, 5.0),
        breathing_amplitude=(1.0, 2.0),
        breathing_period=(3.5, 5.0),
        appearance=Appearance(
            mucosa_rgb=((0.80, 0.90), (0.50, 0.60), (0.36, 0.46)),
            vessel_rgb=(0.55, 0.20, 0.12),
            specular=(0.40, 0.60),
            shininess=(0.5, 0.8),
            target_rgb=(0.78, 0.30, 0.26),
        ),
        max_steps=320,
        insertion_mm_per_step=3.0,
    ),
}

# Instructed-target descriptions. When a look-alike distractor exists, the instruction names
# the target so that only a grounded policy can tell them apart.
TARGET_CHOICES: dict[str, tuple[str, ...]] = {
    "ureteroscopy": ("upper", "middle", "lower"),  # which calyx holds the target stone
    "esophagoscopy": ("proximal", "distal"),  # lesion before or after the look-alike polyp
    "ercp": ("major",),  # the major papilla; the minor papilla is the look-alike
}


def check_task(task: str) -> ProcedureSpec:
    if task not in SPECS:
        raise ValueError(f"Unknown endoscope task {task!r}; valid choices: {', '.join(PROCEDURES)}.")
    return SPECS[task]


def check_instruction_target(task: str, target: str | None) -> str | None:
    """A counterfactual instruction's target: None, or one of the procedure's TARGET_CHOICES."""
    if target is not None and target not in TARGET_CHOICES[check_task(task).name]:
        raise ValueError(
            f"instruction_target {target!r} is not a target of {task}; valid choices: "
            f"{', '.join(TARGET_CHOICES[task])} (None: the target the seed draws)."
        )
    return target


def check_shift(shift: str | None) -> str | None:
    if shift in (None, "", "none"):
        return None
    if shift not in SHIFTS:
        raise ValueError(f"Unknown zero-shot shift {shift!r}; valid choices: none, {', '.join(SHIFTS)}.")
    return shift


def apply_shift(spec: ProcedureSpec, shift: str | None) -> ProcedureSpec:
    """Return the spec under a zero-shot shift. Every shifted range lies outside training's."""
    shift = check_shift(shift)
    if shift is None:
        return spec
    app = spec.appearance
    if shift == "reflectance":
        # Training specular <= 0.60, shininess <= 0.9: a wet, mirror-like mucosa instead.
        return replace(spec, appearance=replace(app, specular=(0.95, 1.0), shininess=(0.97, 1.0)))
    if shift == "texture":
        return replace(spec, appearance=replace(app, texture_kind="striped", texture_scale=(14.0, 18.0)))
    if shift == "geometry":
        lo, hi = spec.bend_amplitude
        rlo, rhi = spec.lumen_radius
        return replace(
            spec,
            bend_amplitude=(hi * 1.25, hi * 1.45),  # more tortuous than any training lumen
            lumen_radius=(rlo * 0.80, rlo * 0.90),  # and narrower
        )
    if shift == "target_shape":
        return replace(spec, appearance=replace(app, target_shape="box"))
    if shift == "target_size":
        return replace(spec, appearance=replace(app, target_size_scale=(0.55, 0.65)))
    if shift == "target_color":
        return replace(spec, appearance=replace(app, target_rgb=(0.25, 0.55, 0.30)))
    raise AssertionError(shift)


__all__ = [
    "PROCEDURES",
    "SHIFTS",
    "SPECS",
    "TARGET_CHOICES",
    "Appearance",
    "ProcedureSpec",
    "apply_shift",
    "check_instruction_target",
    "check_shift",
    "check_task",
]
