"""One entry point for every dataset: ``load_dataset(spec)``.

Spec forms (paths may be relative to the working directory)::

    vprbench:DIR                               VPR-Bench folder (query/, ref/, ground_truth_new.npy)
    traverses:QUERY_DIR,DB_DIR[,TOLERANCE]     aligned traverses, +-TOLERANCE frames (default 1)
    csv:QUERY_CSV,DB_CSV                       path,easting,northing per image
    utm:QUERY_DIR,DB_DIR                       file names @east@north@...@.jpg
    mat:FILE.mat[,IMAGE_ROOT]                  NetVLAD dbStruct (Pittsburgh / Tokyo)
    patchnetvlad:QUERY_LIST,DB_LIST,GT.npz[,IMAGE_ROOT]
    NAME                                       a named dataset (see list_datasets())

Named datasets are looked up under ``data_root`` or ``$MRNETVLAD_DATA``; when their files are
missing the error says where they are expected and how to obtain them.
"""

from __future__ import annotations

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
from mrnetvlad.errors import MRNetVLADError

DATA_ENV = "MRNETVLAD_DATA"

SPEC_FORMS = (
    "vprbench:DIR",
    "traverses:QUERY_DIR,DB_DIR[,TOLERANCE]",
    "csv:QUERY_CSV,DB_CSV",
    "utm:QUERY_DIR,DB_DIR",
    "mat:FILE.mat[,IMAGE_ROOT]",
    "patchnetvlad:QUERY_LIST,DB_LIST,GT.npz[,IMAGE_ROOT]",
)


@dataclass(frozen=True)
class NamedDataset:
    """A registry entry: where its files live under the data root and how to get them."""

    name: str
    description: str
    expected: tuple[str, ...]  # paths relative to the data root that must exist
    obtain: str
    loader: Callable[[Path, float | None, bool], Dataset]


def _vprbench_entry(name: str, folder: str, description: str) -> NamedDataset:
    return NamedDataset(
        name=name,
        description=description,
        expected=(f"{folder}/query/", f"{folder}/ref/", f"{folder}/ground_truth_new.npy"),
        obtain="download the VPR-Bench dataset archive (https://github.com/MubarizZaffar/VPR-Bench) "
        f"and unpack it as {folder}/",
        loader=lambda root, radius, check: read_vprbench(root / folder, name=name),
    )


def _pitts_entry(name: str, mat: str) -> NamedDataset:
    return NamedDataset(
        name=name,
        description=f"Pittsburgh {name.split('-')[0][5:]} ({name.split('-')[1]}), NetVLAD dbStruct, 25 m",
        expected=(f"pittsburgh/datasets/{mat}", "pittsburgh/000/", "pittsburgh/queries_real/"),
        obtain="request Pittsburgh 250k from the NetVLAD authors "
        "(https://www.di.ens.fr/willow/research/netvlad/); unpack images to pittsburgh/ and the "
        "dbStruct specs (netvlad_v100_datasets.tar.gz) to pittsburgh/datasets/",
        loader=lambda root, radius, check: read_netvlad_mat(
            root / "pittsburgh" / "datasets" / mat,
            image_root=root / "pittsburgh",
            radius=DEFAULT_RADII["pittsburgh"] if radius is None else radius,
            check_images=check,
            name=name,
        ),
    )


def _csv_entry(name: str, folder: str, radius_key: str, description: str, obtain: str) -> NamedDataset:
    return NamedDataset(
        name=name,
        description=description,
        expected=(f"{folder}/query.csv", f"{folder}/database.csv"),
        obtain=obtain,
        loader=lambda root, radius, check: read_csv_pair(
            root / folder / "query.csv",
            root / folder / "database.csv",
            radius=DEFAULT_RADII[radius_key] if radius is None else radius,
            check_images=check,
            name=name,
        ),
    )


_REGISTRY: dict[str, NamedDataset] = {}


def _register(entry: NamedDataset) -> None:
    _REGISTRY[entry.name] = entry


_register(
    NamedDataset(
        name="corridor",
        description="VPR-Bench Corridor: 111 queries / 111 refs, +-2 frames",
        expected=("corridor/query/", "corridor/ref/", "corridor/ground_truth_new.npy"),
        obtain="shipped in the project's shared data folder (set MRNETVLAD_DATA), or VPR-Bench",
        loader=lambda root, radius, check: read_vprbench(root / "corridor", name="corridor"),
    )
)
_register(
    NamedDataset(
        name="nordland64",
        description="Nordland 64x32, winter queries vs summer database, 3576 frames, +-1 frame",
        expected=("nordland64/winter/", "nordland64/summer/"),
        obtain="shipped in the project's shared data folder (set MRNETVLAD_DATA)",
        loader=lambda root, radius, check: read_traverses(
            root / "nordland64" / "winter",
            root / "nordland64" / "summer",
            tolerance=1 if radius is None else int(radius),
            name="nordland64",
        ),
    )
)
for _n, _m in (
    ("pitts30k-test", "pitts30k_test.mat"),
    ("pitts30k-val", "pitts30k_val.mat"),
    ("pitts250k-test", "pitts250k_test.mat"),
    ("pitts250k-val", "pitts250k_val.mat"),
):
    _register(_pitts_entry(_n, _m))
_register(
    NamedDataset(
        name="tokyo247",
        description="Tokyo 24/7: 315 queries vs 75984 database crops (6332 panoramas x 12), 25 m",
        expected=("tokyo247/datasets/tokyo247.mat", "tokyo247/247query_v3/"),
        obtain="request Tokyo 24/7 from its authors (http://www.ok.ctrl.titech.ac.jp/~torii/project/247/); "
        "unpack database crops to tokyo247/, queries to tokyo247/247query_v3/ and the NetVLAD "
        "dbStruct tokyo247.mat to tokyo247/datasets/",
        loader=lambda root, radius, check: read_netvlad_mat(
            root / "tokyo247" / "datasets" / "tokyo247.mat",
            image_root=root / "tokyo247",
            radius=DEFAULT_RADII["tokyo"] if radius is None else radius,
            check_images=check,
            name="tokyo247",
        ),
    )
)
_register(
    _csv_entry(
        "berlin-kudamm", "berlin_kudamm", "kudamm", "Mapillary Berlin Kudamm, 50 m",
        "get the Berlin Kudamm set (Warburg et al., Mapillary SLS / Patch-NetVLAD supplementary) "
        "and write berlin_kudamm/query.csv and database.csv as path,easting,northing",
    )
)
_register(
    _csv_entry(
        "oxford", "oxford", "oxford", "Oxford RobotCar (3-in-1 protocol), 40 m",
        "download Oxford RobotCar traverses (https://robotcar-dataset.robots.ox.ac.uk/) and write "
        "oxford/query.csv and database.csv as path,easting,northing",
    )
)
for _n, _f, _d in (
    ("17places", "17places", "VPR-Bench 17 Places"),
    ("crossseason", "CrossSeason_CoHOG_Dataset", "VPR-Bench Cross-Season"),
    ("essex3in1", "ESSEX3IN1_dataset", "VPR-Bench ESSEX3IN1"),
    ("gardenspoint", "GardensPointWalking", "VPR-Bench Gardens Point Walking"),
    ("living", "Living", "VPR-Bench Living room"),
    ("nordland-vprbench", "Nordland", "VPR-Bench Nordland"),
    ("pittsburgh-vprbench", "Pittsburgh", "VPR-Bench Pittsburgh (1000 queries)"),
    ("spedtest", "SPEDTEST", "VPR-Bench SPEDTest"),
    ("synthia-nighttofall", "Synthia-NightToFall", "VPR-Bench Synthia night-to-fall"),
    ("tokyo247-vprbench", "Tokyo247", "VPR-Bench Tokyo 24/7 (315 queries)"),
    ("inria-holidays", "inria_holidays", "VPR-Bench INRIA Holidays"),
):
    _register(_vprbench_entry(_n, _f, _d))


def list_datasets() -> dict[str, str]:
    """Named datasets and a one-line description of each."""
    return {name: entry.description for name, entry in _REGISTRY.items()}


def _data_root(data_root: Path | None) -> Path | None:
    if data_root is not None:
        return Path(data_root)
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else None


def _split(spec: str, kind: str, min_parts: int, max_parts: int) -> list[str]:
    parts = [p.strip() for p in spec.split(",")]
    if not (min_parts <= len(parts) <= max_parts) or any(not p for p in parts):
        form = next(f for f in SPEC_FORMS if f.startswith(kind + ":"))
        raise MRNetVLADError(f"dataset spec '{kind}:{spec}': expected {form}")
    return parts


def load_dataset(
    spec: str,
    radius: float | None = None,
    data_root: Path | None = None,
    check_images: bool = True,
) -> Dataset:
    """Build a :class:`Dataset` from a spec string (see the module docstring).

    Args:
        spec: ``FORMAT:ARGS`` or a named dataset.
        radius: positive radius overriding the dataset's default (metres; frames for traverse
            formats, where it is the tolerance).
        data_root: root of the named datasets; default ``$MRNETVLAD_DATA``.
        check_images: verify that every listed image file exists (formats that list names).

    Raises:
        MRNetVLADError: unknown spec, missing files, or any mismatch between the parts.
    """
    spec = spec.strip()
    kind, sep, rest = spec.partition(":")
    # A Windows drive letter ("C:\...") is not a format prefix.
    if sep and len(kind) > 1:
        if kind == "vprbench":
            return read_vprbench(_split(rest, kind, 1, 1)[0])
        if kind == "traverses":
            p = _split(rest, kind, 2, 3)
            if len(p) == 3:
                try:
                    tol = int(p[2])
                except ValueError as err:
                    raise MRNetVLADError(f"dataset spec '{spec}': tolerance '{p[2]}' is not an integer") from err
            else:
                tol = 1 if radius is None else int(radius)
            return read_traverses(p[0], p[1], tolerance=tol)
        if kind == "csv":
            p = _split(rest, kind, 2, 2)
            return read_csv_pair(p[0], p[1], radius=radius, check_images=check_images)
        if kind == "utm":
            p = _split(rest, kind, 2, 2)
            return read_utm_folders(p[0], p[1], radius=radius)
        if kind == "mat":
            p = _split(rest, kind, 1, 2)
            return read_netvlad_mat(p[0], image_root=p[1] if len(p) > 1 else None,
                                    radius=radius, check_images=check_images)
        if kind == "patchnetvlad":
            p = _split(rest, kind, 3, 4)
            return read_patchnetvlad(p[0], p[1], p[2], image_root=p[3] if len(p) > 3 else None,
                                     radius=radius, check_images=check_images)
    entry = _REGISTRY.get(spec.lower())
    if entry is None:
        raise MRNetVLADError(
            f"unknown dataset '{spec}': expected one of the forms {'; '.join(SPEC_FORMS)}; "
            f"or a named dataset: {', '.join(_REGISTRY)}"
        )
    root = _data_root(data_root)
    if root is None:
        raise MRNetVLADError(
            f"dataset '{entry.name}': no data root; set {DATA_ENV} (or pass --data-root) to the "
            f"folder holding {', '.join(entry.expected)}"
        )
    missing = [e for e in entry.expected if not (root / e).exists()]
    if missing:
        raise MRNetVLADError(
            f"dataset '{entry.name}': missing {', '.join(str(root / m) for m in missing)}; "
            f"to obtain it: {entry.obtain}"
        )
    return entry.loader(root, radius, check_images)
