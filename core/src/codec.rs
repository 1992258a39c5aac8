//! The codec: control messages are JSON objects carrying `"v"` (the protocol version);
//! messages with bulk arrays (images, depth, point clouds) are framed as
//!
//! ```text
//! b"GAMB" | u32 LE header length | header JSON | raw little-endian arrays
//! ```
//!
//! where the header is the control message plus `"blobs": [{name, dtype, shape, offset,
//! nbytes}]` describing each array (offsets from the start of the array section). Bulk
//! arrays never travel as JSON number lists. See PROTOCOL.md.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The protocol version every message carries as `"v"`.
pub const PROTOCOL_VERSION: u32 = 2;

/// The oldest version this peer reads. Version 2 only added optional fields and keys
/// (`RobotInfo`'s description of the robot, `sim/info`), so a version-1 message is read
/// as version 2 with them absent.
pub const MIN_PROTOCOL_VERSION: u32 = 1;

/// Magic bytes of a framed message with bulk arrays.
pub const BULK_MAGIC: &[u8; 4] = b"GAMB";

/// Element type of a bulk array; always little-endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    U8,
    U16,
    F32,
    F64,
}

impl DType {
    pub fn size_bytes(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::U16 => 2,
            DType::F32 => 4,
            DType::F64 => 8,
        }
    }
}

/// How a bulk array is described in the header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlobDesc {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub nbytes: usize,
}

/// One decoded bulk array.
#[derive(Debug, Clone, PartialEq)]
pub struct Blob {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

/// A bulk array to encode, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct BlobRef<'a> {
    pub name: &'a str,
    pub dtype: DType,
    pub shape: &'a [usize],
    pub bytes: &'a [u8],
}

/// What went wrong decoding a message.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("message is not valid JSON: {0}")]
    NotJson(String),
    #[error("message has no protocol version field `v`")]
    MissingVersion,
    #[error("unsupported protocol version {got} (this peer speaks {min} to {max})")]
    UnsupportedVersion { got: u64, min: u32, max: u32 },
    #[error("field `{field}`: {message}")]
    Schema { field: String, message: String },
    #[error("framed message: {0}")]
    Framing(String),
    #[error("blob `{name}`: {message}")]
    Blob { name: String, message: String },
}

impl CodecError {
    /// The field the error is about, if any (for error replies).
    pub fn field(&self) -> Option<String> {
        match self {
            CodecError::Schema { field, .. } => Some(field.clone()),
            CodecError::MissingVersion | CodecError::UnsupportedVersion { .. } => Some("v".into()),
            CodecError::Blob { name, .. } => Some(format!("blobs.{name}")),
            _ => None,
        }
    }
}

/// Encodes a control message as JSON.
pub fn encode_json<T: Serialize>(msg: &T) -> Vec<u8> {
    // Serializing our own plain-data types cannot fail (no maps with non-string keys).
    serde_json::to_vec(msg).unwrap_or_default()
}

/// Whether this peer speaks protocol version `v`.
fn speaks(v: u64) -> bool {
    (u64::from(MIN_PROTOCOL_VERSION)..=u64::from(PROTOCOL_VERSION)).contains(&v)
}

fn check_version(value: &serde_json::Value) -> Result<(), CodecError> {
    match value.get("v") {
        None => Err(CodecError::MissingVersion),
        Some(v) => match v.as_u64() {
            Some(got) if speaks(got) => Ok(()),
            Some(got) => Err(CodecError::UnsupportedVersion { got, min: MIN_PROTOCOL_VERSION, max: PROTOCOL_VERSION }),
            None => Err(CodecError::Schema { field: "v".into(), message: "must be an unsigned integer".into() }),
        },
    }
}

fn from_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, CodecError> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        CodecError::Schema {
            field: if path == "." { "(message)".into() } else { path },
            message: e.into_inner().to_string(),
        }
    })
}

/// Decodes a JSON control message: checks the version, then the schema, naming the
/// offending field.
pub fn decode_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    // An empty payload is a request without its message: no version to read.
    if bytes.is_empty() {
        return Err(CodecError::MissingVersion);
    }
    if bytes.starts_with(BULK_MAGIC) {
        let (value, _) = split_bulk(bytes)?;
        check_version(&value)?;
        return from_value(value);
    }
    // The common case, a well-formed message of a supported version, straight into its
    // type; anything else takes the path below, which names what is wrong.
    if let Some(msg) = decode_well_formed(bytes) {
        return Ok(msg);
    }
    let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| CodecError::NotJson(e.to_string()))?;
    check_version(&value)?;
    from_value(value)
}

/// `bytes` decoded without the intermediate `serde_json::Value` (two scans, no tree),
/// when it carries a supported `v` and matches `T`; `None` otherwise. It decodes what
/// the tree would (the same number parsing), and refuses what the tree might read
/// differently (a repeated key), which then goes the careful way.
fn decode_well_formed<T: DeserializeOwned>(bytes: &[u8]) -> Option<T> {
    #[derive(Deserialize)]
    struct Version {
        v: Option<u64>,
    }
    let v = serde_json::from_slice::<Version>(bytes).ok()?.v?;
    speaks(v).then(|| serde_json::from_slice(bytes).ok()).flatten()
}

/// Encodes a control header and bulk arrays into one framed message.
pub fn encode_bulk<T: Serialize>(header: &T, blobs: &[BlobRef<'_>]) -> Vec<u8> {
    let mut value = serde_json::to_value(header).unwrap_or(serde_json::Value::Null);
    let mut offset = 0usize;
    let descs: Vec<BlobDesc> = blobs
        .iter()
        .map(|b| {
            let d = BlobDesc {
                name: b.name.to_owned(),
                dtype: b.dtype,
                shape: b.shape.to_vec(),
                offset,
                nbytes: b.bytes.len(),
            };
            offset += b.bytes.len();
            d
        })
        .collect();
    if let serde_json::Value::Object(map) = &mut value {
        map.insert("blobs".into(), serde_json::to_value(&descs).unwrap_or_default());
    }
    let header_bytes = serde_json::to_vec(&value).unwrap_or_default();
    let mut out = Vec::with_capacity(8 + header_bytes.len() + offset);
    out.extend_from_slice(BULK_MAGIC);
    out.extend_from_slice(&(header_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(&header_bytes);
    for b in blobs {
        out.extend_from_slice(b.bytes);
    }
    out
}

fn split_bulk(bytes: &[u8]) -> Result<(serde_json::Value, &[u8]), CodecError> {
    if bytes.len() < 8 || !bytes.starts_with(BULK_MAGIC) {
        return Err(CodecError::Framing("missing GAMB magic and header length".into()));
    }
    let len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
    let end = 8usize.checked_add(len).filter(|e| *e <= bytes.len()).ok_or_else(|| {
        CodecError::Framing(format!("header length {len} runs past the message ({} bytes)", bytes.len()))
    })?;
    let value: serde_json::Value =
        serde_json::from_slice(&bytes[8..end]).map_err(|e| CodecError::NotJson(e.to_string()))?;
    Ok((value, &bytes[end..]))
}

/// Decodes a framed message: the typed header (version checked) and its arrays, each
/// checked against its declared dtype, shape and extent.
pub fn decode_bulk<T: DeserializeOwned>(bytes: &[u8]) -> Result<(T, Vec<Blob>), CodecError> {
    if bytes.is_empty() {
        return Err(CodecError::MissingVersion);
    }
    let (mut value, payload) = split_bulk(bytes)?;
    check_version(&value)?;
    let descs: Vec<BlobDesc> = match value.as_object_mut().and_then(|m| m.remove("blobs")) {
        Some(v) => from_value(v).map_err(|e| match e {
            CodecError::Schema { field, message } => CodecError::Schema { field: format!("blobs{field}"), message },
            other => other,
        })?,
        None => Vec::new(),
    };
    let mut blobs = Vec::with_capacity(descs.len());
    for d in descs {
        // Sizes come from the wire: checked, so that a hostile header is an error, not
        // an overflow.
        let needed = d.shape.iter().try_fold(d.dtype.size_bytes(), |acc, &n| acc.checked_mul(n));
        if needed != Some(d.nbytes) {
            let needed = needed.map_or_else(|| "more than the address space".to_owned(), |n| n.to_string());
            return Err(CodecError::Blob {
                name: d.name,
                message: format!("shape {:?} of {:?} needs {needed} bytes, header says {}", d.shape, d.dtype, d.nbytes),
            });
        }
        let end = d.offset.checked_add(d.nbytes).filter(|e| *e <= payload.len()).ok_or_else(|| CodecError::Blob {
            name: d.name.clone(),
            message: format!(
                "{} bytes at offset {} run past the array section ({} bytes)",
                d.nbytes,
                d.offset,
                payload.len()
            ),
        })?;
        blobs.push(Blob { name: d.name, dtype: d.dtype, shape: d.shape, bytes: payload[d.offset..end].to_vec() });
    }
    Ok((from_value(value)?, blobs))
}

/// Little-endian bytes of f32 values: borrowed on a little-endian machine (no copy),
/// converted otherwise.
pub fn f32_le_bytes(values: &[f32]) -> std::borrow::Cow<'_, [u8]> {
    #[cfg(target_endian = "little")]
    {
        std::borrow::Cow::Borrowed(bytemuck::cast_slice(values))
    }
    #[cfg(not(target_endian = "little"))]
    {
        std::borrow::Cow::Owned(values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }
}

/// Little-endian bytes of f32 values.
pub fn f32_to_le_bytes(values: &[f32]) -> Vec<u8> {
    f32_le_bytes(values).into_owned()
}

/// f32 values from little-endian bytes (a trailing partial value is ignored).
pub fn f32_from_le_bytes(bytes: &[u8]) -> Vec<f32> {
    let whole = &bytes[..bytes.len() / 4 * 4];
    #[cfg(target_endian = "little")]
    {
        bytemuck::pod_collect_to_vec(whole)
    }
    #[cfg(not(target_endian = "little"))]
    {
        whole.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }
}

/// Little-endian bytes of u16 values: borrowed on a little-endian machine.
pub fn u16_le_bytes(values: &[u16]) -> std::borrow::Cow<'_, [u8]> {
    #[cfg(target_endian = "little")]
    {
        std::borrow::Cow::Borrowed(bytemuck::cast_slice(values))
    }
    #[cfg(not(target_endian = "little"))]
    {
        std::borrow::Cow::Owned(values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }
}

/// Little-endian bytes of u16 values.
pub fn u16_to_le_bytes(values: &[u16]) -> Vec<u8> {
    u16_le_bytes(values).into_owned()
}

/// u16 values from little-endian bytes (a trailing odd byte is ignored).
pub fn u16_from_le_bytes(bytes: &[u8]) -> Vec<u16> {
    let whole = &bytes[..bytes.len() / 2 * 2];
    #[cfg(target_endian = "little")]
    {
        bytemuck::pod_collect_to_vec(whole)
    }
    #[cfg(not(target_endian = "little"))]
    {
        whole.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Serialize, Deserialize, PartialEq)]
    struct Msg {
        v: u32,
        name: String,
        items: Vec<Item>,
    }
    #[derive(Debug, Serialize, Deserialize, PartialEq)]
    struct Item {
        q_rad: [f64; 2],
    }

    #[test]
    fn json_round_trip_and_errors_name_the_field() {
        let m = Msg { v: PROTOCOL_VERSION, name: "a".into(), items: vec![Item { q_rad: [1.0, 2.0] }] };
        let back: Msg = decode_json(&encode_json(&m)).unwrap();
        assert_eq!(back, m);
        let err = decode_json::<Msg>(br#"{"v":1,"name":"a","items":[{"q_rad":[1.0]}]}"#).unwrap_err();
        assert_eq!(err.field().as_deref(), Some("items[0].q_rad"), "{err}");
        let err = decode_json::<Msg>(br#"{"v":7,"name":"a","items":[]}"#).unwrap_err();
        assert!(matches!(err, CodecError::UnsupportedVersion { got: 7, .. }), "{err}");
        assert!(matches!(decode_json::<Msg>(br#"{"name":"a"}"#), Err(CodecError::MissingVersion)));
        assert!(matches!(decode_json::<Msg>(b"nope"), Err(CodecError::NotJson(_))));
    }

    #[test]
    fn the_direct_decode_reads_what_the_tree_reads() {
        let slow = |b: &[u8]| -> Msg {
            let value: serde_json::Value = serde_json::from_slice(b).unwrap();
            from_value(value).unwrap()
        };
        for raw in [
            r#"{"v":1,"name":"a","items":[{"q_rad":[0.1,-2.5e-3]}]}"#,
            r#"{"v":2,"extra":{"nested":[1,2]},"name":"b","items":[{"q_rad":[1,2]}]}"#,
            r#"{"name":"c","items":[{"q_rad":[0.30000000000000004,1.7976931348623157e308]}],"v":2}"#,
        ] {
            let direct = decode_well_formed::<Msg>(raw.as_bytes()).expect(raw);
            assert_eq!(direct, slow(raw.as_bytes()), "{raw}");
            for (a, b) in direct.items[0].q_rad.iter().zip(slow(raw.as_bytes()).items[0].q_rad) {
                assert_eq!(a.to_bits(), b.to_bits(), "{raw}");
            }
        }
        // A repeated key: the direct decode declines; the tree keeps the last value.
        let raw = br#"{"v":2,"name":"first","name":"last","items":[]}"#;
        assert!(decode_well_formed::<Msg>(raw).is_none());
        assert_eq!(decode_json::<Msg>(raw).unwrap().name, "last");
        // Versions it does not speak, and a `v` that is no integer, go the careful way.
        assert!(decode_well_formed::<Msg>(br#"{"v":9,"name":"a","items":[]}"#).is_none());
        assert!(decode_well_formed::<Msg>(br#"{"v":"2","name":"a","items":[]}"#).is_none());
    }

    #[test]
    fn bulk_round_trip_and_bad_frames() {
        let m = Msg { v: PROTOCOL_VERSION, name: "frame".into(), items: vec![] };
        let depth = f32_to_le_bytes(&[1.0, f32::NAN, 2.5, 0.0]);
        let rgb = [1u8, 2, 3, 4, 5, 6];
        let bytes = encode_bulk(
            &m,
            &[
                BlobRef { name: "depth", dtype: DType::F32, shape: &[2, 2], bytes: &depth },
                BlobRef { name: "rgb", dtype: DType::U8, shape: &[1, 2, 3], bytes: &rgb },
            ],
        );
        let (back, blobs): (Msg, _) = decode_bulk(&bytes).unwrap();
        assert_eq!(back, m);
        assert_eq!(blobs[1].bytes, rgb);
        let d = f32_from_le_bytes(&blobs[0].bytes);
        assert!(d[1].is_nan() && d[2] == 2.5);
        // Sizes that overflow are errors naming the blob, not panics.
        for (shape, offset, nbytes) in
            [(vec![usize::MAX / 2, 4], 0, 8), (vec![2, 2], usize::MAX - 1, 16), (vec![1 << 40, 1 << 40], 0, 0)]
        {
            let mut v = serde_json::to_value(&m).unwrap();
            v["blobs"] = serde_json::json!([{"name": "huge", "dtype": "f32", "shape": shape, "offset": offset, "nbytes": nbytes}]);
            let header = serde_json::to_vec(&v).unwrap();
            let mut raw = BULK_MAGIC.to_vec();
            raw.extend_from_slice(&(header.len() as u32).to_le_bytes());
            raw.extend_from_slice(&header);
            raw.extend_from_slice(&[0; 16]);
            let err = decode_bulk::<Msg>(&raw).unwrap_err();
            assert!(matches!(&err, CodecError::Blob { name, .. } if name == "huge"), "{err}");
        }
        // Truncated payload: the blob that runs past the end is named.
        let err = decode_bulk::<Msg>(&bytes[..bytes.len() - 2]).unwrap_err();
        assert!(matches!(&err, CodecError::Blob { name, .. } if name == "rgb"), "{err}");
        assert!(matches!(decode_bulk::<Msg>(b"GAMB\xff\xff\x00\x00{}"), Err(CodecError::Framing(_))));
    }
}
