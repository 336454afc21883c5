"""DICOM files written by the tests (pydicom): datasets and single CT slices."""

from __future__ import annotations

import pytest


def dicom_dataset(sop_class, series):
    """An empty CT dataset of ``sop_class`` in ``series``, with its file meta information."""
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = sop_class, meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID, ds.Modality = series, "CT"
    return ds


def ct_slice(path, z, pixels, series="1.2.3.4", orientation=(1, 0, 0, 0, 1, 0), position=None) -> None:
    """Write one CT slice of int16 ``pixels`` at height ``z`` (rescaled by -1024 to Hounsfield units)."""
    pytest.importorskip("pydicom")
    from pydicom.uid import CTImageStorage

    ds = dicom_dataset(CTImageStorage, series)
    ds.Rows, ds.Columns = pixels.shape
    ds.PixelSpacing = [0.6, 0.8]  # between rows, between columns
    ds.ImageOrientationPatient = list(orientation)
    ds.ImagePositionPatient = list(position if position is not None else (-50.0, -40.0, z))
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    ds.RescaleSlope, ds.RescaleIntercept = 1.0, -1024.0
    ds.PixelData = pixels.astype("<i2").tobytes()
    ds.save_as(str(path), enforce_file_format=True)
