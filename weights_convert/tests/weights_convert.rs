//! weights_convert: refusal of code in pickles, contract checking, real-torch round trips, damage.
//!
//! Fixtures in `tests/fixtures/` were written by the real `torch.save` (torch 2.1.2) through
//! `tests/make_fixture.py`; the crafted files of the other tests come from `support`.

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use sha2::{Digest, Sha256};
use support::{rewrite_zip, write_checkpoint, write_zip, CraftTensor, Pickle};
use weights_convert::pickle::{self, Value};
use weights_convert::{
    check, convert, read_checkpoint, Contract, Error, MetaValue, Model, SourceFormat, TensorData,
    TorchDtype,
};

fn fixture(name: &str) -> PathBuf {
    testdata::package_dir().join("tests/fixtures").join(name)
}

fn tiny_contract() -> Contract {
    Model::PointPillarsKitti3Class
        .contract_from_file(fixture("tiny_pointpillars_keys.tsv"))
        .unwrap()
}

fn expected() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture("tiny_expected.json")).unwrap()).unwrap()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn values_sha256(data: &TensorData) -> String {
    let bytes: Vec<u8> = match data {
        TensorData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        TensorData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    };
    hex(&Sha256::digest(&bytes))
}

/// Compares with the values torch wrote to the JSON: floats as f32 (they are f32 values; parsing
/// their decimal form may be off by an f64 ulp, which rounds away), integers exactly.
fn assert_values(data: &TensorData, json: &serde_json::Value, what: &str) {
    let json = json.as_array().unwrap();
    match data {
        TensorData::F32(v) => {
            let want: Vec<f32> = json.iter().map(|x| x.as_f64().unwrap() as f32).collect();
            assert_eq!(v, &want, "{what}");
        }
        TensorData::I64(v) => {
            let want: Vec<i64> = json.iter().map(|x| x.as_i64().unwrap()).collect();
            assert_eq!(v, &want, "{what}");
        }
    }
}

// ---------------------------------------------------------------- refusing code

fn malicious_zip(dir: &Path, pkl: Vec<u8>) -> PathBuf {
    let p = dir.join("evil.pth");
    write_zip(&p, "archive", &pkl, &[]);
    p
}

#[test]
fn refuses_globals_outside_the_allow_list_by_name_and_runs_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("pwned");
    let cmd = format!("touch {}", marker.display());
    let cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "posix.system",
            Pickle::new()
                .global("posix", "system")
                .str(&cmd)
                .op(&[0x85])
                .op(b"R")
                .stop(),
        ),
        (
            "os.system",
            Pickle::new()
                .global("os", "system")
                .str(&cmd)
                .op(&[0x85])
                .op(b"R")
                .stop(),
        ),
        (
            "builtins.eval",
            Pickle::new()
                .stack_global("builtins", "eval")
                .str(&format!("__import__('os').system('{cmd}')"))
                .op(&[0x85])
                .op(b"R")
                .stop(),
        ),
        (
            "subprocess.Popen",
            Pickle::new()
                .global("subprocess", "Popen")
                .mark()
                .str("touch")
                .str(&marker.to_string_lossy())
                .op(b"l")
                .op(&[0x85])
                .op(b"R")
                .stop(),
        ),
        (
            "builtins.getattr",
            Pickle::new().global("builtins", "getattr").stop(),
        ),
        // A torch global that is not a tensor rebuild is refused too.
        (
            "torch.hub.load",
            Pickle::new().global("torch.hub", "load").stop(),
        ),
    ];
    for (global, pkl) in cases {
        let p = malicious_zip(dir.path(), pkl);
        let err = read_checkpoint(&p).unwrap_err();
        assert_eq!(err.forbidden_global(), Some(global), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains(&format!("`{global}`")) && msg.contains("archive/data.pkl"),
            "{msg}"
        );
        assert!(msg.contains("nothing was executed"), "{msg}");
        assert!(!marker.exists(), "{global}: the pickle's command ran");
    }
}

#[test]
fn refuses_a_forbidden_global_hidden_inside_a_valid_state_dict() {
    // A real torch file whose backward_hooks argument of one tensor was replaced by os.system(...)
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("pwned");
    let t = CraftTensor::f32("w", "0", &[2]);
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict").op(b")R(").str("w");
    p.global("torch._utils", "_rebuild_tensor_v2").mark();
    p.mark()
        .str("storage")
        .global("torch", "FloatStorage")
        .str("0")
        .str("cpu")
        .int(2)
        .op(b"tQ");
    p.int(0).ints(&t.shape).ints(&t.stride).op(&[0x89]);
    p.global("os", "system")
        .str(&format!("touch {}", marker.display()))
        .op(&[0x85])
        .op(b"R");
    p.op(b"tRu");
    let pkl = p.stop();
    let path = dir.path().join("hidden.pth");
    write_zip(&path, "archive", &pkl, &[("0".into(), vec![0; 8])]);
    let err = read_checkpoint(&path).unwrap_err();
    assert_eq!(err.forbidden_global(), Some("os.system"), "{err}");
    assert!(!marker.exists());
    // and through the CLI: non-zero exit, the global named, no output written
    let out = dir.path().join("out.safetensors");
    let run = Command::new(env!("CARGO_BIN_EXE_weights_convert"))
        .args(["--model", "pointpillars-kitti-3class"])
        .arg(&path)
        .arg(&out)
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("`os.system`"));
    assert!(!out.exists() && !marker.exists());
}

#[test]
fn refuses_globals_in_the_legacy_format_too() {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = Vec::new();
    // magic number, protocol version, sys_info, then the object
    bytes.extend([
        0x80, 2, 0x8a, 10, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.',
    ]);
    bytes.extend(Pickle::new().op(b"M").op(&1001u16.to_le_bytes()).stop());
    bytes.extend(
        Pickle::new()
            .op(b"}")
            .str("little_endian")
            .op(&[0x88])
            .op(b"s")
            .stop(),
    );
    bytes.extend(
        Pickle::new()
            .global("nt", "system")
            .str("calc")
            .op(&[0x85])
            .op(b"R")
            .stop(),
    );
    let p = dir.path().join("legacy_evil.pth");
    std::fs::write(&p, bytes).unwrap();
    let err = read_checkpoint(&p).unwrap_err();
    assert_eq!(err.forbidden_global(), Some("nt.system"), "{err}");
}

#[test]
fn unknown_meta_classes_are_refused_unless_allowed_as_inert() {
    let dir = tempfile::tempdir().unwrap();
    let t = CraftTensor::f32("w", "0", &[2]);
    let mut p = Pickle::new();
    p.op(b"}(")
        .str("meta")
        .global("mypkg.utils", "Thing")
        .op(b")R")
        .str("state_dict");
    p.global("collections", "OrderedDict")
        .op(b")R(")
        .str("w")
        .tensor(&t)
        .op(b"u")
        .op(b"u");
    let path = dir.path().join("meta.pth");
    write_zip(&path, "archive", &p.stop(), &[("0".into(), vec![0; 8])]);
    let err = read_checkpoint(&path).unwrap_err();
    assert_eq!(err.forbidden_global(), Some("mypkg.utils.Thing"));
    let opts = weights_convert::ReadOptions {
        extra_inert_globals: vec!["mypkg.utils.Thing".into()],
        ..Default::default()
    };
    let ck = weights_convert::read_checkpoint_with(&path, &opts).unwrap();
    assert_eq!(ck.meta, Some(MetaValue::Opaque("mypkg.utils.Thing".into())));
    assert_eq!(ck.tensors.len(), 1);
}

// ---------------------------------------------------------------- contracts

#[test]
fn builtin_contracts_are_the_reference_lists() {
    let pp = Model::PointPillarsKitti3Class.contract();
    assert_eq!(pp.num_tensors(), 126);
    assert_eq!(pp.num_parameters(), 4_834_888);
    assert_eq!(
        pp.get("voxel_encoder.pfn_layers.0.linear.weight")
            .unwrap()
            .shape,
        vec![64, 10]
    );
    let fr = Model::FasterRcnnR101FpnKitti3ClassStock.contract();
    assert_eq!(fr.num_tensors(), 654);
    assert_eq!(
        fr.get("backbone.conv1.weight").unwrap().shape,
        vec![64, 3, 7, 7]
    );
    assert!(Contract::parse("x", "x", "a.b\t[1, x]\n").is_err());
    assert!(Contract::parse("x", "x", "a.b\t[1]\na.b\t[2]\n").is_err());
    assert_eq!(
        Contract::parse("x", "x", "s\t[]\n").unwrap().entries[0].shape,
        Vec::<usize>::new()
    );
}

#[test]
fn names_the_model_of_a_wrong_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let keys = support::tsv_keys(include_str!(
        "../contracts/mmdet_faster_rcnn_r101_fpn_3class_keys.tsv"
    ));
    let tensors: Vec<CraftTensor> = keys
        .iter()
        .enumerate()
        .map(|(i, (k, _))| CraftTensor::f32(k, &i.to_string(), &[1]))
        .collect();
    let path = dir.path().join("faster_rcnn.pth");
    write_checkpoint(&path, &tensors, true);
    let out = dir.path().join("out.safetensors");
    let err = convert(&path, &Model::PointPillarsKitti3Class.contract(), &out).unwrap_err();
    let Error::Mismatch(r) = &err else {
        panic!("{err}")
    };
    let looks = r.looks_like.as_deref().unwrap();
    // every tensor crafted as [1]: nothing tells the 4-anchor release from the 3-anchor stock
    // variant (same keys), so both are named
    assert_eq!(
        r.looks_like_models,
        [
            "faster-rcnn-r101-fpn-kitti3class",
            "faster-rcnn-r101-fpn-kitti3class-stock"
        ],
        "{looks}"
    );
    assert!(
        looks.starts_with(
            "this looks like Faster R-CNN R101-FPN of the HybridLateCascadeFusion release"
        ) && looks.contains(" or mmdet Faster R-CNN R101-FPN, stock 3 anchors"),
        "{looks}"
    );
    assert!(
        looks.contains("backbone.layer1...") && looks.contains("not mmdet3d PointPillars"),
        "{looks}"
    );
    assert_eq!(r.unexpected.len(), 654);
    assert_eq!(r.missing.len(), 126 - 20, "num_batches_tracked is optional");
    assert!(!out.exists());
    // The right contract accepts the keys and lists every mis-shaped one.
    let err = check(
        &read_checkpoint(&path).unwrap(),
        &Model::FasterRcnnR101FpnKitti3ClassStock.contract(),
    )
    .unwrap_err();
    let Error::Mismatch(r) = &err else {
        panic!("{err}")
    };
    assert!(r.looks_like.is_none() && r.missing.is_empty() && r.unexpected.is_empty());
    assert_eq!(
        r.misshaped.len(),
        654,
        "all crafted as [1], num_batches_tracked ([]) included"
    );
}

#[test]
fn lists_every_missing_unexpected_and_misshaped_key() {
    let text = std::fs::read_to_string(fixture("tiny_pointpillars_keys.tsv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    // drop two keys (-> unexpected), add two (-> missing), change three shapes (-> mis-shaped)
    let dropped: Vec<String> = vec![lines.remove(0), lines.remove(10)];
    lines.push("extra.one\t[3]".into());
    lines.push("extra.two.weight\t[2, 2]".into());
    let mut reshaped = Vec::new();
    for i in [20, 40, 60] {
        let (k, _) = lines[i].split_once('\t').unwrap();
        reshaped.push(k.to_string());
        lines[i] = format!("{k}\t[999]");
    }
    let contract = Contract::parse("edited", "edited PointPillars", &lines.join("\n")).unwrap();
    assert_eq!(lines.len(), 126);
    let ck = read_checkpoint(fixture("tiny_pointpillars.pth")).unwrap();
    let err = check(&ck, &contract).unwrap_err();
    let Error::Mismatch(r) = &err else {
        panic!("{err}")
    };
    let names = |v: Vec<String>| v;
    assert_eq!(
        names(r.missing.iter().map(|m| m.0.clone()).collect()),
        vec!["extra.one".to_string(), "extra.two.weight".to_string()]
    );
    let mut unexpected: Vec<String> = r.unexpected.iter().map(|m| m.0.clone()).collect();
    unexpected.sort();
    let mut want: Vec<String> = dropped
        .iter()
        .map(|l| l.split('\t').next().unwrap().to_string())
        .collect();
    want.sort();
    assert_eq!(unexpected, want);
    assert_eq!(
        r.misshaped.iter().map(|m| m.0.clone()).collect::<Vec<_>>(),
        reshaped
    );
    assert!(r.misshaped.iter().all(|m| m.1 == vec![999]));
    assert!(r.looks_like.is_none(), "same model, only some keys differ");
    let msg = err.to_string();
    for k in want
        .iter()
        .chain(&reshaped)
        .chain(["extra.one".to_string(), "extra.two.weight".to_string()].iter())
    {
        assert!(msg.contains(k.as_str()), "{k} not in\n{msg}");
    }
    assert!(
        msg.contains("2 missing, 2 unexpected, 3 mis-shaped"),
        "{msg}"
    );
}

#[test]
fn strips_a_data_parallel_prefix() {
    let dir = tempfile::tempdir().unwrap();
    let c = Contract::parse("m", "m", "a.weight\t[2, 3]\nb.bias\t[3]\n").unwrap();
    let tensors = vec![
        CraftTensor::f32("module.a.weight", "0", &[2, 3]),
        CraftTensor::f32("module.b.bias", "1", &[3]),
    ];
    let path = dir.path().join("dp.pth");
    write_checkpoint(&path, &tensors, false);
    let out = dir.path().join("dp.safetensors");
    convert(&path, &c, &out).unwrap();
    let bytes = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names = st.names();
    names.sort();
    assert_eq!(names, vec!["a.weight", "b.bias"]);
}

// ---------------------------------------------------------------- real torch files

#[test]
fn round_trip_of_a_real_torch_zip_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("tiny_pointpillars.pth");
    let out = dir.path().join("tiny.safetensors");
    let contract = tiny_contract();
    let summary = convert(&src, &contract, &out).unwrap();
    let file_sha = hex(&Sha256::digest(std::fs::read(&src).unwrap()));
    assert_eq!(summary.sha256, file_sha);
    assert_eq!(summary.tensors, 106);
    #[cfg(unix)]
    {
        // the output follows the umask like any new file (not a private temporary's 0600)
        use std::os::unix::fs::PermissionsExt;
        let plain = dir.path().join("plain");
        std::fs::write(&plain, b"").unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(
            mode(&out),
            mode(&plain),
            "permissions of the written safetensors"
        );
    }
    assert_eq!(summary.dropped.len(), 20);

    let exp = expected();
    let exp_pp = exp["tiny_pointpillars"].as_object().unwrap();
    let bytes = std::fs::read(&out).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let md = header.metadata().as_ref().unwrap();
    assert_eq!(md["source_sha256"], file_sha);
    assert_eq!(md["model"], "pointpillars-kitti-3class");
    assert_eq!(md["source_file"], "tiny_pointpillars.pth");
    assert!(
        md["source_format"].starts_with("pytorch zip (tiny_pointpillars/data.pkl, version 3)"),
        "{md:?}"
    );
    assert_eq!(md["torch_dtype"], "float32");
    assert_eq!(md["format"], "pt");

    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    names.sort();
    let mut want: Vec<String> = contract
        .entries
        .iter()
        .filter(|e| !e.key.ends_with("num_batches_tracked"))
        .map(|e| e.key.clone())
        .collect();
    want.sort();
    assert_eq!(
        names, want,
        "exactly the contract's keys, num_batches_tracked dropped"
    );
    for name in &names {
        let v = st.tensor(name).unwrap();
        let e = &exp_pp[name.as_str()];
        assert_eq!(v.dtype(), safetensors::Dtype::F32, "{name}");
        let shape: Vec<usize> = e["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(v.shape(), shape.as_slice(), "{name}");
        assert_eq!(
            hex(&Sha256::digest(v.data())),
            e["sha256"].as_str().unwrap(),
            "{name} values"
        );
        if let Some(vals) = e.get("values") {
            let got: Vec<f32> = v
                .data()
                .chunks(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            assert_values(&TensorData::F32(got), vals, name);
        }
    }
}

#[test]
fn reads_meta_strides_offsets_and_shared_storages_of_a_real_torch_file() {
    let ck = read_checkpoint(fixture("tiny_pointpillars.pth")).unwrap();
    assert!(
        matches!(&ck.format, SourceFormat::TorchZip { prefix, version } if prefix == "tiny_pointpillars" && version.as_deref() == Some("3"))
    );
    assert!(ck.wrapped);
    assert_eq!(ck.top_level_keys, vec!["meta", "state_dict", "optimizer"]);
    assert_eq!(ck.tensors.len(), 126);
    let exp = expected();
    for t in &ck.tensors {
        let e = &exp["tiny_pointpillars"][t.name.as_str()];
        assert_eq!(
            values_sha256(&t.data),
            e["sha256"].as_str().unwrap(),
            "{}",
            t.name
        );
        assert_eq!(t.dtype.torch_name(), e["dtype"].as_str().unwrap());
    }
    let nbt = ck.get("backbone.blocks.0.1.num_batches_tracked").unwrap();
    assert_eq!(nbt.dtype, TorchDtype::I64);
    assert!(nbt.shape.is_empty());
    assert_values(
        &nbt.data,
        &exp["tiny_pointpillars"]["backbone.blocks.0.1.num_batches_tracked"]["values"],
        "nbt",
    );
    assert!(
        ck.notes
            .iter()
            .any(|n| n == "1 non-contiguous tensor(s) made contiguous"),
        "{:?}",
        ck.notes
    );

    let meta = ck.meta.as_ref().unwrap();
    let s = |x: &str| MetaValue::Str(x.into());
    assert_eq!(
        meta.get("CLASSES"),
        Some(&MetaValue::List(vec![
            s("Pedestrian"),
            s("Cyclist"),
            s("Car")
        ]))
    );
    assert_eq!(meta.get("epoch"), Some(&MetaValue::Int(160)));
    assert_eq!(meta.get("lr"), Some(&MetaValue::Float(0.001)));
    assert_eq!(
        meta.get("hook_msgs").and_then(|h| h.get("last_ckpt")),
        Some(&s("work_dirs/epoch_160.pth"))
    );
    assert_eq!(
        meta.get("best_score"),
        Some(&MetaValue::Opaque("numpy.core.multiarray.scalar".into()))
    );
    assert_eq!(
        meta.get("history"),
        Some(&MetaValue::Opaque(
            "numpy.core.multiarray._reconstruct".into()
        ))
    );
    assert_eq!(
        meta.get("digest"),
        Some(&MetaValue::Bytes(vec![0, 255, b'a', b'b']))
    );
    assert_eq!(meta.get("tags"), Some(&MetaValue::List(vec![s("kitti")])));
    assert_eq!(
        meta.get("dtype"),
        Some(&MetaValue::Opaque("torch.float32".into()))
    );
}

#[test]
fn the_legacy_format_reads_the_same_tensors() {
    let zip = read_checkpoint(fixture("tiny_pointpillars.pth")).unwrap();
    let legacy = read_checkpoint(fixture("tiny_pointpillars_legacy.pth")).unwrap();
    assert_eq!(legacy.format, SourceFormat::TorchLegacy);
    assert_eq!(legacy.tensors, zip.tensors);
    assert_eq!(legacy.meta, zip.meta);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("legacy.safetensors");
    let s = convert(
        fixture("tiny_pointpillars_legacy.pth"),
        &tiny_contract(),
        &out,
    )
    .unwrap();
    assert_eq!(s.tensors, 106);
    assert!(s.source_format.contains("legacy"));
}

#[test]
fn widens_half_bfloat16_double_and_integer_tensors_of_a_real_torch_file() {
    let ck = read_checkpoint(fixture("tiny_dtypes.pth")).unwrap();
    assert!(!ck.wrapped, "a bare state_dict");
    assert!(ck.meta.is_none());
    let exp = expected();
    for t in &ck.tensors {
        let e = &exp["tiny_dtypes"][t.name.as_str()];
        assert_eq!(
            t.dtype.torch_name(),
            e["dtype"].as_str().unwrap(),
            "{}",
            t.name
        );
        let shape: Vec<usize> = e["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(t.shape, shape, "{}", t.name);
        assert_values(&t.data, &e["values"], &t.name);
        assert_eq!(
            matches!(t.data, TensorData::F32(_)),
            t.dtype.is_float(),
            "{}",
            t.name
        );
    }
    assert_eq!(ck.get("empty").unwrap().numel(), 0);
    assert_eq!(ck.get("scalar").unwrap().f32_data(), Some(&[3.25f32][..]));
    for note in [
        "2 float16 tensor(s) widened to float32",
        "1 bfloat16 tensor(s) widened to float32",
        "1 float64 tensor(s) widened to float32",
    ] {
        assert!(
            ck.notes.iter().any(|n| n == note),
            "{note} not in {:?}",
            ck.notes
        );
    }
}

// ---------------------------------------------------------------- damaged files

fn storage_key_of(pth: &Path, tensor: &str) -> String {
    // which storage a tensor lives in, from the fixture's own pickle
    use std::io::Read;
    let mut a = zip::ZipArchive::new(std::fs::File::open(pth).unwrap()).unwrap();
    let mut pkl = Vec::new();
    a.by_name("tiny_pointpillars/data.pkl")
        .unwrap()
        .read_to_end(&mut pkl)
        .unwrap();
    let v = pickle::decode(&pkl, 0, &[]).unwrap().value;
    let Value::Dict(top) = &v else { panic!() };
    let sd = pickle::dict_get(&top.borrow(), "state_dict").unwrap();
    let Value::Dict(sd) = &sd else { panic!() };
    let t = pickle::dict_get(&sd.borrow(), tensor).unwrap();
    let Value::Tensor(t) = &t else { panic!() };
    t.storage.key.clone()
}

#[test]
fn a_truncated_zip_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture("tiny_pointpillars.pth")).unwrap();
    let p = dir.path().join("cut.pth");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let err = read_checkpoint(&p).unwrap_err();
    assert!(matches!(err, Error::Zip { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("cut.pth") && msg.contains("truncated"),
        "{msg}"
    );
    // legacy, cut anywhere: an error, never a panic
    let legacy = std::fs::read(fixture("tiny_pointpillars_legacy.pth")).unwrap();
    for cut in (0..legacy.len()).step_by(97) {
        std::fs::write(&p, &legacy[..cut]).unwrap();
        assert!(read_checkpoint(&p).is_err(), "cut at {cut}");
    }
}

#[test]
fn every_truncation_of_a_real_pickle_is_an_error_not_a_panic() {
    use std::io::Read;
    let mut a =
        zip::ZipArchive::new(std::fs::File::open(fixture("tiny_pointpillars.pth")).unwrap())
            .unwrap();
    let mut pkl = Vec::new();
    a.by_name("tiny_pointpillars/data.pkl")
        .unwrap()
        .read_to_end(&mut pkl)
        .unwrap();
    assert!(pickle::decode(&pkl, 0, &[]).is_ok());
    for cut in 0..pkl.len() - 1 {
        assert!(pickle::decode(&pkl[..cut], 0, &[]).is_err(), "cut at {cut}");
    }
    // and single-byte corruptions never panic
    for i in (0..pkl.len()).step_by(7) {
        let mut bad = pkl.clone();
        bad[i] ^= 0x5a;
        let _ = pickle::decode(&bad, 0, &[]);
    }
}

#[test]
fn a_missing_storage_names_the_entry_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("tiny_pointpillars.pth");
    let key = storage_key_of(&src, "neck.deblocks.1.0.weight");
    let entry = format!("tiny_pointpillars/data/{key}");
    let p = dir.path().join("nostorage.pth");
    rewrite_zip(&src, &p, |name, data| (name != entry).then_some(data));
    let err = read_checkpoint(&p).unwrap_err();
    assert!(
        matches!(&err, Error::MissingStorage { entry: e, key: k, .. } if *e == entry && k == "neck.deblocks.1.0.weight"),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("nostorage.pth")
            && msg.contains(&entry)
            && msg.contains("neck.deblocks.1.0.weight"),
        "{msg}"
    );
}

#[test]
fn a_storage_too_short_for_its_tensor_names_the_entry_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("tiny_pointpillars.pth");
    let key = storage_key_of(&src, "bbox_head.conv_reg.weight");
    let entry = format!("tiny_pointpillars/data/{key}");
    let p = dir.path().join("short.pth");
    rewrite_zip(&src, &p, |name, mut data| {
        if name == entry {
            data.truncate(data.len() - 4);
        }
        Some(data)
    });
    let err = read_checkpoint(&p).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(&err, Error::StorageTooShort { key: k, need, have, .. } if k == "bbox_head.conv_reg.weight" && *need == *have + 4),
        "{msg}"
    );
    assert!(
        msg.contains("short.pth") && msg.contains(&entry) && msg.contains("[42, 18, 1, 1]"),
        "{msg}"
    );
}

#[test]
fn not_a_checkpoint_and_not_a_state_dict_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("junk.pth");
    std::fs::write(&p, b"hello").unwrap();
    assert!(read_checkpoint(&p)
        .unwrap_err()
        .to_string()
        .contains("not a PyTorch checkpoint"));
    let p = dir.path().join("list.pth");
    write_zip(&p, "archive", &Pickle::new().op(b"]").stop(), &[]);
    assert!(read_checkpoint(&p)
        .unwrap_err()
        .to_string()
        .contains("not a dict of tensors"));
    let p = dir.path().join("dict.pth");
    write_zip(
        &p,
        "archive",
        &Pickle::new().op(b"}").str("model").int(3).op(b"s").stop(),
        &[],
    );
    let msg = read_checkpoint(&p).unwrap_err().to_string();
    assert!(
        msg.contains("no `state_dict`") && msg.contains("model"),
        "{msg}"
    );
    let err = read_checkpoint(dir.path().join("absent.pth")).unwrap_err();
    assert!(matches!(err, Error::Io { .. }) && err.to_string().contains("absent.pth"));
}

// ---------------------------------------------------------------- the binary

#[test]
fn cli_converts_atomically_and_reports_failures_in_full() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pp.safetensors");
    let bin = env!("CARGO_BIN_EXE_weights_convert");
    let run = Command::new(bin)
        .args(["--model", "pointpillars-kitti-3class", "--contract"])
        .arg(fixture("tiny_pointpillars_keys.tsv"))
        .arg(fixture("tiny_pointpillars.pth"))
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let sha = hex(&Sha256::digest(
        std::fs::read(fixture("tiny_pointpillars.pth")).unwrap(),
    ));
    assert!(
        stdout.contains(&sha)
            && stdout.contains("106 written")
            && stdout.contains("non-contiguous"),
        "{stdout}"
    );
    assert!(out.exists());
    let entries: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(entries.len(), 1, "no temporary file left: {entries:?}");

    // The real-size contract rejects the tiny file: every key mis-shaped, exit 1, output untouched.
    std::fs::write(&out, b"previous").unwrap();
    let run = Command::new(bin)
        .args(["--model", "pointpillars-kitti-3class"])
        .arg(fixture("tiny_pointpillars.pth"))
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    // 103: the head's biases ([18], [42], [12]) keep their real sizes in the tiny variant
    assert!(
        stderr.contains("0 missing, 0 unexpected, 103 mis-shaped"),
        "{stderr}"
    );
    assert_eq!(
        stderr.matches("expected [").count(),
        103,
        "every mis-shaped key listed"
    );
    assert_eq!(std::fs::read(&out).unwrap(), b"previous");

    let run = Command::new(bin)
        .args(["--model", "yolo", "a", "b"])
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("pointpillars-kitti-3class"));
}
