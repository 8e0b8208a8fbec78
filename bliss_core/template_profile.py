"""What the pipeline knows about a built-in template beyond its arrays: the subject its scans show, the
skeleton subset g fits, how g starts, and how a scan of that subject is checked at ingest.

Two built-in templates: `anny-7k` (the body, the default) and `anny-head` (Anny's head and neck). A template
file carries its name; `profile_of(name)` gives its profile. A user-supplied template of another name is
treated as a body (the behaviour before there was a second template); its skeleton must then have the body's
FIT bones (`FitModel` says so otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from bliss_core.errors import TemplateError

__all__ = ["BODY", "HEAD", "PROFILES", "TemplateProfile", "profile_of", "template_names"]


@dataclass(frozen=True)
class TemplateProfile:
    """Per-template settings that are not arrays (see the module doc)."""

    name: str
    #: "body" (a standing person, whole) or "head" (head and neck): what a scan of this template shows.
    subject: str
    #: The bones g optimizes, each after its parent; every other bone moves rigidly with its nearest listed
    #: ancestor.
    fit_bones: tuple[str, ...]
    #: Name prefixes of the fitted bones whose rotation varies little (the pose prior's narrow spread,
    #: `FitConfig.trunk_prior_deg`); the others get `pose_prior_deg`.
    trunk_prefixes: tuple[str, ...]
    #: The (left, right) upper-arm bones whose start angle g searches (`fit_start._choose_arm_angles`); None:
    #: no arms.
    arm_bones: tuple[str, str] | None
    #: The canonical axis along which a scan of this subject is widest horizontally: "x" (left-right: a body
    #: with its arms out) or "y" (front-back: a head, nose to back). g's facing candidates align it with the
    #: scan's widest horizontal direction.
    widest_axis: str
    #: Plausible height of a scan (its robust vertical extent) in metres; it decides the units of a scan file.
    scan_height_range_m: tuple[float, float]
    #: Check that a scan is one person standing upright (`plausibility.check_standing_body`).
    check_standing: bool
    #: Detect a scan's up axis (y or z, the larger extent: a body is taller than it is deep) when it is not
    #: given; False: z unless given (a head can be deeper, nose to back, than it is tall).
    detect_up_axis: bool
    #: One line for `--help` and reports.
    description: str
    #: BlissConfig settings (a partial nested dict) that a workspace of this template starts from; the user's
    #: settings override them (`BlissConfig.coerce(config, template=...)`).
    config_defaults: dict = field(default_factory=dict)
    #: Segments of the skeleton whose lengths g fits beside the shape space (`FitConfig.bone_length_sd`), each
    #: (a fitted bone, the joint at its far end): lengthening one moves everything that hangs from the bone (its
    #: subtree) along the segment. A space of a few registrations cannot say every body's proportions.
    length_segments: tuple[tuple[str, str], ...] = ()
    #: The unit in which the benchmark report prints lengths: "cm" (a body) or "mm" (a head, whose errors are a
    #: few millimetres). Tables keep centimetres (`*_cm` columns) whatever the template.
    report_unit: str = "cm"


BODY = TemplateProfile(
    name="anny-7k", subject="body",
    fit_bones=("root", "spine05", "spine03", "spine01", "neck01", "head", "clavicle.L", "clavicle.R",
               "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R",
               "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R"),
    trunk_prefixes=("spine", "neck", "head", "clavicle"), arm_bones=("upperarm01.L", "upperarm01.R"),
    widest_axis="x", scan_height_range_m=(0.5, 2.5), check_standing=True, detect_up_axis=True,
    description="Anny's body decimated to 6,890 vertices, canonical T-pose (the default)",
    # the spine, neck, shoulders and arms; the legs' lengths changed nothing, the feet's made the feet's error
    # worse (their soles are never scanned), the hands' did not help (docs/BENCHMARKS.md, *Proportions*)
    length_segments=(("spine05", "spine03"), ("spine03", "spine01"), ("spine01", "neck01"), ("neck01", "head"),
                     ("clavicle.L", "upperarm01.L"), ("clavicle.R", "upperarm01.R"),
                     ("upperarm01.L", "lowerarm01.L"), ("upperarm01.R", "lowerarm01.R"),
                     ("lowerarm01.L", "wrist.L"), ("lowerarm01.R", "wrist.R")))

HEAD = TemplateProfile(
    name="anny-head", subject="head",
    # the neck chain, the skull and the jaw; the face's expression bones (lips, cheeks, eyelids...) and the
    # tongue move with the head or the jaw
    fit_bones=("root", "neck01", "neck02", "neck03", "head", "jaw"),
    trunk_prefixes=("root", "neck", "head", "jaw"), arm_bones=None,
    widest_axis="y", scan_height_range_m=(0.12, 0.6), check_standing=False, detect_up_axis=False,
    description="Anny's head and neck (4,200 vertices, no eyeballs or tongue), canonical neutral pose",
    # the final fit at a head's scale: its errors are millimetres and its mesh ~3x finer than the body's, so a
    # 3 mm reach and a stiffer Laplacian; the pose alone (the coefficients with it let the head slide).
    # At the body's settings it took f's X' from 3.7 to 5.5 mm centred (docs/BENCHMARKS.md, *Heads*).
    # f trains every epoch: on heads its first gain over the starting weights can come after more than
    # NJFConfig.patience epochs (the head demo's f kept epoch 21 of 40; stopped after 12 it kept epoch 0, and the
    # registration went from 3.50 to 3.71 mm). And the paper's acceptance rule: a head's registrations are too
    # far from their truths, for how little heads differ, to help the space (every one but the outliers in it:
    # round 2's registration 3.61 mm against 3.53; docs/BENCHMARKS.md, *The head demo under the acceptance rule*)
    config_defaults={"final_fit": {"radius": 0.003, "laplacian_weight": 10000.0, "fit_betas": False},
                     "njf": {"patience": None}, "acceptance": "paper"},
    report_unit="mm")

PROFILES = {p.name: p for p in (BODY, HEAD)}


def template_names() -> tuple[str, ...]:
    """Names of the built-in templates, the default first."""
    return tuple(PROFILES)


def profile_of(name: str) -> TemplateProfile:
    """The profile of the template called `name` (a user template of another name: the body's)."""
    if not isinstance(name, str) or not name:
        raise TemplateError(f"a template name must be a non-empty string, got {name!r}")
    return PROFILES.get(name, BODY)
