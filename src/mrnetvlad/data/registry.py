"""One entry point for every dataset: ``load_dataset(spec)``.

Spec forms (paths may be relative to the working directory), one per registered format::

    vprbench:DIR                               VPR-Bench folder (query/, ref/, ground_truth_new.npy)
    traverses:QUERY_DIR,DB_DIR[,TOLERANCE]     aligned traverses, +-TOLERANCE frames (default 1)
    csv:QUERY_CSV,DB_CSV                       path,easting,northing per image
    utm:QUERY_DIR,DB_DIR                       file names @east@north@...@.jpg
    mat:FILE.mat[,IMAGE_ROOT]                  NetVLAD dbStruct (Pittsburgh / Tokyo)
    patchnetvlad:QUERY_LIST,DB_LIST,GT.npz[,IMAGE_ROOT]
    NAME                                       a named dataset (see list_datasets())

A format is a reader function registered once with :func:`register_format` (the recipe is
``docs/extend/dataset.md``); a named dataset is a :class:`NamedDataset` registered with
:func:`register_dataset`. Named datasets are looked up under ``data_root`` or
``$MRNETVLAD_DATA``; when their files are missing the error says where they are expected and how
to obtain them.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mrnetvlad.data.common import DEFAULT_RADII
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.folders import read_csv_pair, read_traverses, read_utm_folders
from mrnetvlad.data.netvlad_mat import read_netvlad_mat
from mrnetvlad.data.patchnetvlad import read_patchnetvlad
from mrnetvlad.data.vprbench import read_vprbench
from mrnetvlad.errors import MRNetVLADError, UnusedSetting

DATA_ENV = "MRNETVLAD_DATA"

#: A reader: the spec's comma-separated parts as positional arguments; ``radius=`` and
#: ``check_images=`` are passed when its signature names them. It returns a :class:`Dataset`.
Reader = Callable[..., Dataset]


@dataclass(frozen=True)
class DatasetFormat:
    """A registered spec kind: ``form`` (e.g. ``"csv:QUERY_CSV,DB_CSV"``) and its reader."""

    kind: str
    form: str
    reader: Reader
    min_parts: int
    max_parts: int
    values: tuple[str, ...] = ()  # the form's parts that are not paths (traverses' TOLERANCE)


#: Every registered spec kind by name (filled by :func:`register_format`).
DATASET_FORMATS: dict[str, DatasetFormat] = {}


def _arity(form: str) -> tuple[int, int]:
    """Required and total part counts of a form: ``"mat:FILE[,ROOT]"`` -> (1, 2)."""
    body = form.partition(":")[2]
    required, _, optional = body.partition("[")
    n_req = len([p for p in required.split(",") if p.strip()])
    return n_req, n_req + optional.count(",")


def register_format(kind: str, form: str, reader: Reader, values: tuple[str, ...] = ()) -> DatasetFormat:
    """Make ``KIND:ARGS`` specs load with ``reader``; returns the entry.

    ``form`` documents the arguments, ``[,OPTIONAL]`` parts in brackets (the part counts are read
    from it); every part is a path except those named in ``values``. Re-registering a kind
    replaces it.
    """
    if not kind.isidentifier() or len(kind) < 2 or form.partition(":")[0] != kind:
        raise MRNetVLADError(f"dataset format {kind!r}: form {form!r} must start with '{kind}:'")
    lo, hi = _arity(form)
    entry = DatasetFormat(kind, form, reader, lo, hi, tuple(values))
    DATASET_FORMATS[kind] = entry
    return entry


def spec_forms() -> tuple[str, ...]:
    """Every spec form, e.g. for help texts and error messages."""
    return tuple(f.form for f in DATASET_FORMATS.values())


def _read_traverses_spec(query_dir: str, db_dir: str, tolerance: str | None = None,
                         radius: float | None = None) -> Dataset:
    """``traverses:`` parts; the tolerance (frames) comes from the spec, else ``radius``, else 1."""
    if tolerance is not None:
        try:
            tol = int(tolerance)
        except ValueError as err:
            raise MRNetVLADError(
                f"dataset spec 'traverses:{query_dir},{db_dir},{tolerance}': tolerance '{tolerance}' is not an integer"
            ) from err
        if radius is not None:
            raise UnusedSetting("radius", f"dataset spec 'traverses:{query_dir},{db_dir},{tolerance}' sets the "
                                f"tolerance ({tolerance} frames)", f"--radius {radius:g}")
    else:
        tol = 1 if radius is None else frames_of(radius)
    return read_traverses(query_dir, db_dir, tolerance=tol)


def frames_of(radius: float) -> int:
    """A traverse dataset's radius: a whole number of frames (2.5 was once cut to 2 silently)."""
    if float(radius) != int(radius):
        raise MRNetVLADError(f"radius: a traverse dataset's tolerance is in frames; expected an integer, got {radius:g}")
    return int(radius)


register_format("vprbench", "vprbench:DIR", read_vprbench)
register_format("traverses", "traverses:QUERY_DIR,DB_DIR[,TOLERANCE]", _read_traverses_spec, values=("TOLERANCE",))
register_format("csv", "csv:QUERY_CSV,DB_CSV", read_csv_pair)
register_format("utm", "utm:QUERY_DIR,DB_DIR", read_utm_folders)
register_format("mat", "mat:FILE.mat[,IMAGE_ROOT]", read_netvlad_mat)
register_format("patchnetvlad", "patchnetvlad:QUERY_LIST,DB_LIST,GT.npz[,IMAGE_ROOT]", read_patchnetvlad)

#: The spec forms of the built-in formats (kept for callers that list them).
SPEC_FORMS = spec_forms()


def absolute_spec(spec: str) -> str:
    """``spec`` with its paths made absolute (named datasets as they are): what a run records, so
    that a later command from another folder reads the same images (``traverses:q,db`` recorded
    as given was read against the reader's folder: other images, or none)."""
    kind, sep, rest = spec.strip().partition(":")
    entry = DATASET_FORMATS.get(kind) if sep and len(kind) > 1 else None
    if entry is None:
        return spec
    names = [n.strip(" []") for n in entry.form.partition(":")[2].split(",")]
    parts = [p.strip() for p in rest.split(",")]
    return f"{kind}:" + ",".join(p if not p or (i < len(names) and names[i] in entry.values) else os.path.abspath(p)
                                 for i, p in enumerate(parts))


def read_spec(kind: str, rest: str, radius: float | None = None, check_images: bool = True) -> Dataset:
    """Load ``KIND:REST`` with the registered reader and check that it returned a valid Dataset."""
    entry = DATASET_FORMATS[kind]
    parts = [p.strip() for p in rest.split(",")]
    if not (entry.min_parts <= len(parts) <= entry.max_parts) or any(not p for p in parts):
        raise MRNetVLADError(f"dataset spec '{kind}:{rest}': expected {entry.form}")
    accepted = inspect.signature(entry.reader).parameters
    if radius is not None and "radius" not in accepted:  # refused, not dropped
        raise UnusedSetting("radius", f"dataset format '{kind}' has its ground truth given", f"--radius {radius:g}")
    options = {k: v for k, v in (("radius", radius), ("check_images", check_images)) if k in accepted}
    dataset = entry.reader(*parts, **options)
    if not isinstance(dataset, Dataset):
        raise MRNetVLADError(
            f"dataset format '{kind}': its reader returned {type(dataset).__name__}, expected a Dataset"
        )
    dataset.validate()  # positives within the database, one row per query
    if radius is not None and dataset.radius != radius:  # a reader taking radius= and not using it
        raise UnusedSetting("radius", f"dataset format '{kind}''s reader made its ground truth with radius "
                            f"{dataset.radius} (Dataset.radius)", f"--radius {radius:g}")
    return dataset


# -- named datasets ------------------------------------------------------------------------------
@dataclass(frozen=True)
class NamedDataset:
    """A named dataset: its folder under the data root, the files it needs, how to get them.

    ``loader(folder, radius, check_images)`` reads it from ``DATA_ROOT/folder``; ``expected``
    are paths relative to that folder.
    """

    name: str
    description: str
    folder: str
    expected: tuple[str, ...]
    obtain: str
    loader: Callable[[Path, float | None, bool], Dataset]

    def missing(self, folder: Path) -> list[Path]:
        """The expected files absent from ``folder``."""
        return [folder / e for e in self.expected if not (folder / e).exists()]


#: Every named dataset by name (filled by :func:`register_dataset`).
NAMED_DATASETS: dict[str, NamedDataset] = {}


def register_dataset(entry: NamedDataset) -> NamedDataset:
    """Make ``entry.name`` a dataset spec of its own."""
    NAMED_DATASETS[entry.name] = entry
    return entry


_VPRBENCH_FILES = ("query/", "ref/", "ground_truth_new.npy")
_VPRBENCH_OBTAIN = ("download the VPR-Bench dataset archive (https://github.com/MubarizZaffar/VPR-Bench) "
                    "and unpack it as {folder}/")


def _vprbench_entry(name: str, folder: str, description: str, obtain: str = _VPRBENCH_OBTAIN,
                    ordered_frames: bool = False) -> NamedDataset:
    """``ordered_frames``: queries and references are both traverses in frame order (sequence
    matching applies; ``Dataset.meta["ordered_frames"]``)."""
    def load(path: Path, radius: float | None, check: bool) -> Dataset:
        if radius is not None:  # refused, not dropped
            raise UnusedSetting("radius", f"dataset {name} has its ground truth given (VPR-Bench)",
                                f"--radius {radius:g}")
        ds = read_vprbench(path, name=name)
        ds.meta["ordered_frames"] = ordered_frames
        return ds

    return NamedDataset(name, description, folder, _VPRBENCH_FILES, obtain.format(folder=folder), load)


def _pitts_entry(name: str, mat: str) -> NamedDataset:
    return NamedDataset(
        name=name,
        description=f"Pittsburgh {name.split('-')[0][5:]} ({name.split('-')[1]}), NetVLAD dbStruct, 25 m",
        folder="pittsburgh",
        expected=(f"datasets/{mat}", "000/", "queries_real/"),
        obtain="request Pittsburgh 250k from the NetVLAD authors "
        "(https://www.di.ens.fr/willow/research/netvlad/); unpack images to pittsburgh/ and the "
        "dbStruct specs (netvlad_v100_datasets.tar.gz) to pittsburgh/datasets/",
        loader=lambda path, radius, check: read_netvlad_mat(
            path / "datasets" / mat, image_root=path,
            radius=DEFAULT_RADII["pittsburgh"] if radius is None else radius, check_images=check, name=name,
        ),
    )


def _csv_entry(name: str, folder: str, radius_key: str, description: str, obtain: str) -> NamedDataset:
    return NamedDataset(
        name, description, folder, ("query.csv", "database.csv"), obtain,
        lambda path, radius, check: read_csv_pair(
            path / "query.csv", path / "database.csv",
            radius=DEFAULT_RADII[radius_key] if radius is None else radius, check_images=check, name=name,
        ),
    )


register_dataset(_vprbench_entry(
    "corridor", "corridor", "VPR-Bench Corridor: 111 queries / 111 refs, +-2 frames",
    "shipped in the project's shared data folder (set MRNETVLAD_DATA to the folder holding {folder}/), "
    "or part of the VPR-Bench datasets (Zaffar et al., IJCV 2021, https://github.com/MubarizZaffar/VPR-Bench), "
    "downloaded by hand on an offline machine", ordered_frames=True,
))
register_dataset(NamedDataset(
    name="nordland64",
    description="Nordland 64x32, winter queries vs summer database, 3576 frames, +-1 frame",
    folder="nordland64",
    expected=("winter/", "summer/"),
    obtain="shipped in the project's shared data folder (set MRNETVLAD_DATA)",
    loader=lambda path, radius, check: read_traverses(
        path / "winter", path / "summer", tolerance=1 if radius is None else frames_of(radius), name="nordland64"),
))
for _n, _m in (
    ("pitts30k-test", "pitts30k_test.mat"),
    ("pitts30k-val", "pitts30k_val.mat"),
    ("pitts250k-test", "pitts250k_test.mat"),
    ("pitts250k-val", "pitts250k_val.mat"),
):
    register_dataset(_pitts_entry(_n, _m))
register_dataset(NamedDataset(
    name="tokyo247",
    description="Tokyo 24/7: 315 queries vs 75984 database crops (6332 panoramas x 12), 25 m",
    folder="tokyo247",
    expected=("datasets/tokyo247.mat", "247query_v3/"),
    obtain="request Tokyo 24/7 from its authors (http://www.ok.ctrl.titech.ac.jp/~torii/project/247/); "
    "unpack database crops to tokyo247/, queries to tokyo247/247query_v3/ and the NetVLAD "
    "dbStruct tokyo247.mat to tokyo247/datasets/",
    loader=lambda path, radius, check: read_netvlad_mat(
        path / "datasets" / "tokyo247.mat", image_root=path,
        radius=DEFAULT_RADII["tokyo"] if radius is None else radius, check_images=check, name="tokyo247"),
))
register_dataset(_csv_entry(
    "berlin-kudamm", "berlin_kudamm", "kudamm", "Mapillary Berlin Kudamm, 50 m",
    "get the Berlin Kudamm set (Warburg et al., Mapillary SLS / Patch-NetVLAD supplementary) "
    "and write berlin_kudamm/query.csv and database.csv as path,easting,northing",
))
register_dataset(_csv_entry(
    "oxford", "oxford", "oxford", "Oxford RobotCar (3-in-1 protocol), 40 m",
    "download Oxford RobotCar traverses (https://robotcar-dataset.robots.ox.ac.uk/) and write "
    "oxford/query.csv and database.csv as path,easting,northing",
))
for _n, _f, _d, *_ordered in (
    ("17places", "17places", "VPR-Bench 17 Places"),
    ("crossseason", "CrossSeason_CoHOG_Dataset", "VPR-Bench Cross-Season"),
    ("essex3in1", "ESSEX3IN1_dataset", "VPR-Bench ESSEX3IN1"),
    ("gardenspoint", "GardensPointWalking", "VPR-Bench Gardens Point Walking"),
    ("living", "Living", "VPR-Bench Living room"),
    ("nordland-vprbench", "Nordland", "VPR-Bench Nordland", True),
    ("pittsburgh-vprbench", "Pittsburgh", "VPR-Bench Pittsburgh (1000 queries)"),
    ("spedtest", "SPEDTEST", "VPR-Bench SPEDTest"),
    ("synthia-nighttofall", "Synthia-NightToFall", "VPR-Bench Synthia night-to-fall"),
    ("tokyo247-vprbench", "Tokyo247", "VPR-Bench Tokyo 24/7 (315 queries)"),
    ("inria-holidays", "inria_holidays", "VPR-Bench INRIA Holidays"),
):
    register_dataset(_vprbench_entry(_n, _f, _d, ordered_frames=bool(_ordered)))


def list_datasets() -> dict[str, str]:
    """Named datasets and a one-line description of each."""
    return {name: entry.description for name, entry in NAMED_DATASETS.items()}


def _data_root(data_root: Path | None) -> Path | None:
    if data_root is not None:
        return Path(data_root)
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else None


def _named(name: str) -> NamedDataset:
    entry = NAMED_DATASETS.get(name.strip().lower())
    if entry is None:
        raise MRNetVLADError(
            f"unknown dataset '{name}': expected one of the forms {'; '.join(spec_forms())}; "
            f"or a named dataset: {', '.join(NAMED_DATASETS)}"
        )
    return entry


def locate_dataset(name: str, data_root: Path | None = None, folder: Path | None = None) -> Path:
    """The folder of named dataset ``name``, checked to hold its files.

    ``folder``: the dataset's own folder, or a data root holding it (tried in that order);
    otherwise ``data_root``, then ``$MRNETVLAD_DATA``, is the data root.
    """
    entry = _named(name)
    if folder is not None:
        candidates = [Path(folder), Path(folder) / entry.folder]
    else:
        root = _data_root(data_root)
        if root is None:
            raise MRNetVLADError(
                f"dataset '{entry.name}': no data root; set {DATA_ENV} to the "
                f"folder holding {', '.join(f'{entry.folder}/{e}' for e in entry.expected)}"
            )
        candidates = [root / entry.folder]
    for c in candidates:
        if not entry.missing(c):
            return c
    raise MRNetVLADError(
        f"dataset '{entry.name}': missing {', '.join(str(m) for m in entry.missing(candidates[-1]))}; "
        f"to obtain it: {entry.obtain}"
    )


def load_dataset(
    spec: str,
    radius: float | None = None,
    data_root: Path | None = None,
    check_images: bool = True,
) -> Dataset:
    """Build a :class:`Dataset` from a spec string (see the module docstring).

    Args:
        spec: ``FORMAT:ARGS`` or a named dataset.
        radius: radius overriding the dataset's default (metres, > 0; frames for traverse
            formats, where it is the tolerance and 0 is the same frame).
        data_root: root of the named datasets; default ``$MRNETVLAD_DATA``.
        check_images: verify that every listed image file exists (formats that list names).

    Raises:
        MRNetVLADError: unknown spec, missing files, or any mismatch between the parts.
    """
    if radius is not None and not radius >= 0:  # 0 is a traverse's "the same frame" (as `traverses:Q,DB,0`)
        raise MRNetVLADError(f"radius: expected >= 0 (metres, > 0; frames for traverses), got {radius:g}")
    spec = spec.strip()
    kind, sep, rest = spec.partition(":")
    # A Windows drive letter ("C:\...") is not a format prefix.
    if sep and len(kind) > 1 and kind in DATASET_FORMATS:
        return read_spec(kind, rest, radius, check_images)
    entry = _named(spec)
    return entry.loader(locate_dataset(entry.name, data_root), radius, check_images)
