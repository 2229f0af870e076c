//! Reading PyTorch checkpoints without Python: both the zip format (torch ≥ 1.6) and the
//! legacy sequential-pickle format that the authors' PyTorch 1.1 wrote (SPEC §11.2).
//!
//! The pickle opcodes are decoded by candle's `pickle::Stack`; this file only walks the
//! resulting object tree, finds the tensors (`_rebuild_tensor_v2`, `_rebuild_parameter`) and
//! reads their storages from wherever the format keeps them.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Seek};
use std::path::Path;

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};

/// Legacy `torch.save` starts with the pickled 80-bit integer 0x1950a86a20f9469cfc6c
/// (PROTO 2, LONG1 of 10 bytes, STOP). It does not fit an i64, so it is matched as bytes
/// rather than decoded.
const LEGACY_MAGIC_PICKLE: [u8; 15] =
    [0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.'];

/// A checkpoint's content: the top-level object (for dict fields such as `epoch`) and every
/// tensor found in it, keyed by its dotted path inside the object (`state_dict.conv1.weight`).
pub struct Checkpoint {
    pub root: Object,
    pub tensors: Vec<(String, Tensor)>,
}

#[derive(Debug, thiserror::Error)]
pub enum TorchError {
    #[error("{path}: {msg}")]
    Format { path: String, msg: String },
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
}

fn ferr(path: &Path, msg: impl Into<String>) -> TorchError {
    TorchError::Format { path: path.display().to_string(), msg: msg.into() }
}

/// Where a storage's bytes are: its dtype and element count, keyed by storage id.
struct StorageRef {
    dtype: DType,
    elements: usize,
}

/// A tensor found in the object tree, before its storage is read.
struct TensorRef {
    name: String,
    storage_key: String,
    dtype: DType,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

/// Read a `.pth` / `.pkl` checkpoint in either format.
pub fn read_checkpoint(path: &Path) -> Result<Checkpoint, TorchError> {
    let io = |source| TorchError::Io { path: path.display().to_string(), source };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut magic = [0u8; 4];
    let n = file.read(&mut magic).map_err(io)?;
    file.rewind().map_err(io)?;
    if n == 4 && &magic == b"PK\x03\x04" {
        read_zip(path, file)
    } else {
        read_legacy(path, file)
    }
}

fn read_one_pickle<R: BufRead>(path: &Path, r: &mut R) -> Result<Object, TorchError> {
    let mut stack = Stack::empty();
    stack.read_loop(r).map_err(|e| ferr(path, format!("not a PyTorch checkpoint (pickle error: {e})")))?;
    stack.finalize().map_err(|e| ferr(path, format!("bad pickle: {e}")))
}

fn read_legacy(path: &Path, file: std::fs::File) -> Result<Checkpoint, TorchError> {
    let mut r = BufReader::new(file);
    let head = r.fill_buf().map_err(|e| ferr(path, e.to_string()))?;
    if !head.starts_with(&LEGACY_MAGIC_PICKLE) {
        // A plain pickle (e.g. the authors' vocabulary): no tensors.
        let root = read_one_pickle(path, &mut r)?;
        return Ok(Checkpoint { root, tensors: vec![] });
    }
    r.consume(LEGACY_MAGIC_PICKLE.len());
    let _protocol = read_one_pickle(path, &mut r)?;
    let _sys_info = read_one_pickle(path, &mut r)?;
    let root = read_one_pickle(path, &mut r)?;
    let keys = read_one_pickle(path, &mut r)?;
    let keys: Vec<String> = match keys {
        Object::List(v) | Object::Tuple(v) => v
            .into_iter()
            .map(|k| k.unicode().map_err(|_| ferr(path, "storage key is not a string")))
            .collect::<Result<_, _>>()?,
        _ => return Err(ferr(path, "missing storage key list")),
    };
    let mut refs = vec![];
    let mut storages = HashMap::new();
    collect_tensors(&root, String::new(), &mut refs, &mut storages)?;
    // Storages follow in key order: u64 element count, then raw little-endian data.
    let mut data: HashMap<String, Vec<u8>> = HashMap::new();
    for key in keys {
        let mut len = [0u8; 8];
        r.read_exact(&mut len).map_err(|e| ferr(path, format!("storage {key}: {e}")))?;
        let elements = u64::from_le_bytes(len) as usize;
        let sref = storages.get(&key).ok_or_else(|| ferr(path, format!("storage {key} not referenced")))?;
        if elements != sref.elements {
            return Err(ferr(path, format!("storage {key}: {elements} elements on disk, {} referenced", sref.elements)));
        }
        let mut buf = vec![0u8; elements * sref.dtype.size_in_bytes()];
        r.read_exact(&mut buf).map_err(|e| ferr(path, format!("storage {key} truncated: {e}")))?;
        data.insert(key, buf);
    }
    let tensors = build_tensors(path, refs, |k| data.get(k).cloned())?;
    Ok(Checkpoint { root, tensors })
}

fn read_zip(path: &Path, file: std::fs::File) -> Result<Checkpoint, TorchError> {
    let mut zip = zip::ZipArchive::new(BufReader::new(file)).map_err(|e| ferr(path, format!("bad zip: {e}")))?;
    let pkl_name = (0..zip.len())
        .filter_map(|i| zip.by_index(i).ok().map(|f| f.name().to_string()))
        .find(|n| n.ends_with("/data.pkl") || n == "data.pkl")
        .ok_or_else(|| ferr(path, "zip checkpoint without data.pkl"))?;
    let dir = pkl_name.strip_suffix("data.pkl").unwrap_or("").to_string();
    let root = {
        let f = zip.by_name(&pkl_name).map_err(|e| ferr(path, e.to_string()))?;
        read_one_pickle(path, &mut BufReader::new(f))?
    };
    let mut refs = vec![];
    let mut storages = HashMap::new();
    collect_tensors(&root, String::new(), &mut refs, &mut storages)?;
    let mut data = HashMap::new();
    for key in storages.keys() {
        let mut f = zip
            .by_name(&format!("{dir}data/{key}"))
            .map_err(|e| ferr(path, format!("storage data/{key}: {e}")))?;
        let mut buf = vec![];
        f.read_to_end(&mut buf).map_err(|e| ferr(path, format!("storage data/{key}: {e}")))?;
        data.insert(key.clone(), buf);
    }
    let tensors = build_tensors(path, refs, |k| data.get(k).cloned())?;
    Ok(Checkpoint { root, tensors })
}

fn storage_dtype(class: &str) -> Option<DType> {
    Some(match class {
        "FloatStorage" => DType::F32,
        "DoubleStorage" => DType::F64,
        "HalfStorage" => DType::F16,
        "BFloat16Storage" => DType::BF16,
        "ByteStorage" | "BoolStorage" => DType::U8,
        "LongStorage" => DType::I64,
        "IntStorage" => DType::I64, // widened below
        _ => return None,
    })
}

fn as_usizes(o: &Object) -> Option<Vec<usize>> {
    match o {
        Object::Tuple(v) | Object::List(v) => v
            .iter()
            .map(|x| match x {
                Object::Int(i) if *i >= 0 => Some(*i as usize),
                Object::Long(i) if *i >= 0 => Some(*i as usize),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

/// Recognise `_rebuild_tensor_v2(storage, offset, size, stride, …)` (possibly wrapped in
/// `_rebuild_parameter`) and return the tensor reference.
fn tensor_ref(obj: &Object, name: &str) -> Option<(TensorRef, StorageRef)> {
    let Object::Reduce { callable, args } = obj else { return None };
    let Object::Class { module_name, class_name } = callable.as_ref() else { return None };
    if module_name == "torch._utils" && class_name == "_rebuild_parameter" {
        let Object::Tuple(a) = args.as_ref() else { return None };
        return tensor_ref(a.first()?, name);
    }
    if !(module_name == "torch._utils" && class_name == "_rebuild_tensor_v2") {
        return None;
    }
    let Object::Tuple(a) = args.as_ref() else { return None };
    let Object::PersistentLoad(pid) = a.first()? else { return None };
    let Object::Tuple(pid) = pid.as_ref() else { return None };
    // ('storage', StorageClass, key, location, numel[, view_metadata])
    let Object::Class { class_name: storage_class, .. } = pid.get(1)? else { return None };
    let Object::Unicode(key) = pid.get(2)? else { return None };
    let elements = match pid.get(4)? {
        Object::Int(i) => *i as usize,
        Object::Long(i) => *i as usize,
        _ => return None,
    };
    let dtype = storage_dtype(storage_class)?;
    let offset = match a.get(1)? {
        Object::Int(i) => *i as usize,
        Object::Long(i) => *i as usize,
        _ => return None,
    };
    let shape = as_usizes(a.get(2)?)?;
    let stride = as_usizes(a.get(3)?)?;
    let dtype = if storage_class == "IntStorage" { DType::U32 } else { dtype };
    Some((
        TensorRef { name: name.to_string(), storage_key: key.clone(), dtype, offset, shape, stride },
        StorageRef { dtype, elements },
    ))
}

fn collect_tensors(
    obj: &Object,
    prefix: String,
    refs: &mut Vec<TensorRef>,
    storages: &mut HashMap<String, StorageRef>,
) -> Result<(), TorchError> {
    if let Some((t, s)) = tensor_ref(obj, &prefix) {
        storages.insert(t.storage_key.clone(), s);
        refs.push(t);
        return Ok(());
    }
    match obj {
        Object::Dict(kv) => {
            for (k, v) in kv {
                let key = match k {
                    Object::Unicode(s) => s.clone(),
                    Object::Int(i) => i.to_string(),
                    Object::Long(i) => i.to_string(),
                    _ => continue,
                };
                let name = if prefix.is_empty() { key } else { format!("{prefix}.{key}") };
                collect_tensors(v, name, refs, storages)?;
            }
        }
        // An OrderedDict built with BUILD on a REDUCE keeps its items in `args`.
        Object::Build { args, .. } => collect_tensors(args, prefix, refs, storages)?,
        _ => {}
    }
    Ok(())
}

fn build_tensors(
    path: &Path,
    refs: Vec<TensorRef>,
    data: impl Fn(&str) -> Option<Vec<u8>>,
) -> Result<Vec<(String, Tensor)>, TorchError> {
    let mut out = Vec::with_capacity(refs.len());
    for t in refs {
        let bytes = data(&t.storage_key).ok_or_else(|| ferr(path, format!("{}: storage missing", t.name)))?;
        let esize = if t.dtype == DType::U32 { 4 } else { t.dtype.size_in_bytes() };
        let numel: usize = t.shape.iter().product();
        // Gather the strided view element by element into a contiguous buffer.
        let mut contiguous = Vec::with_capacity(numel * esize);
        let mut idx = vec![0usize; t.shape.len()];
        for _ in 0..numel {
            let lin = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
            let start = lin * esize;
            let chunk = bytes
                .get(start..start + esize)
                .ok_or_else(|| ferr(path, format!("{}: storage too small for shape {:?}", t.name, t.shape)))?;
            contiguous.extend_from_slice(chunk);
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < t.shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        let tensor = if t.dtype == DType::U32 {
            // int32 storages: widen to i64 (candle has no i32).
            let v: Vec<i64> = contiguous.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64).collect();
            Tensor::from_vec(v, t.shape.clone(), &Device::Cpu)
        } else {
            Tensor::from_raw_buffer(&contiguous, t.dtype, &t.shape, &Device::Cpu)
        }
        .map_err(|e| ferr(path, format!("{}: {e}", t.name)))?;
        out.push((t.name, tensor));
    }
    Ok(out)
}

/// Read a plain pickle file (no tensors), e.g. the authors' vocabulary.
pub fn read_pickle(path: &Path) -> Result<Object, TorchError> {
    let file = std::fs::File::open(path).map_err(|source| TorchError::Io { path: path.display().to_string(), source })?;
    read_one_pickle(path, &mut BufReader::new(file))
}

/// Look a key up in a pickled dict.
pub fn dict_get<'a>(obj: &'a Object, key: &str) -> Option<&'a Object> {
    match obj {
        Object::Dict(kv) => kv.iter().find(|(k, _)| matches!(k, Object::Unicode(s) if s == key)).map(|(_, v)| v),
        Object::Build { args, .. } => dict_get(args, key),
        _ => None,
    }
}
