//! Hostile checkpoints: each crafted file (made here, no binary fixtures) is given to the converter
//! binary as a child process, which must exit with its normal error status (1, never a signal:
//! no stack overflow, no abort on allocation failure), print an error naming the file and what is
//! wrong, and do so within 2 s of CPU time and under 256 MB of peak resident memory.
//!
//! Memory and CPU come from `wait4`'s rusage. Linux records, at `exec`, the high-water RSS of the
//! address space being replaced, and `Command` spawns with vfork (our address space), so the figure
//! is max(this test process, the converter): an upper bound of the converter's peak. This file
//! therefore keeps its own memory small (files are generated in chunks).
#![cfg(unix)]

mod support;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use support::{write_checkpoint, write_zip, CraftTensor, Pickle};

const CPU_BUDGET_S: f64 = 2.0;
/// Wall time is only a guard against hangs (the machine may be loaded); the requirement is CPU.
const WALL_GUARD_S: f64 = 20.0;
const RSS_BUDGET_KB: i64 = 256 * 1024;

struct Outcome {
    code: Option<i32>,
    signal: Option<i32>,
    stderr: String,
    maxrss_kb: i64,
    cpu_s: f64,
    wall_s: f64,
}

/// Runs `weights_convert --model pointpillars-kitti-3class [--contract C] INPUT OUTPUT`.
fn run_converter(input: &Path, contract: Option<&Path>, output: &Path) -> Outcome {
    let dir = output.parent().unwrap();
    let err_path = dir.join(format!(
        "{}.stderr",
        input.file_name().unwrap().to_string_lossy()
    ));
    let err_file = std::fs::File::create(&err_path).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_weights_convert"));
    cmd.args(["--model", "pointpillars-kitti-3class"]);
    if let Some(c) = contract {
        cmd.arg("--contract").arg(c);
    }
    cmd.arg(input)
        .arg(output)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(err_file));
    let t0 = Instant::now();
    let child = cmd.spawn().unwrap();
    let pid = child.id() as libc::pid_t;
    let mut status: libc::c_int = 0;
    // SAFETY: a zeroed rusage is a valid value; wait4 fills it for our own child.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    let wall_s = t0.elapsed().as_secs_f64();
    assert_eq!(r, pid, "wait4: {}", std::io::Error::last_os_error());
    std::mem::forget(child); // reaped above
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    let exited = libc::WIFEXITED(status);
    Outcome {
        code: exited.then(|| libc::WEXITSTATUS(status)),
        signal: libc::WIFSIGNALED(status).then(|| libc::WTERMSIG(status)),
        stderr: std::fs::read_to_string(&err_path).unwrap(),
        maxrss_kb: ru.ru_maxrss,
        cpu_s: tv(ru.ru_utime) + tv(ru.ru_stime),
        wall_s,
    }
}

/// The converter refuses `input` cleanly, in budget, with every `needles` in its message.
fn assert_refused(input: &Path, contract: Option<&Path>, needles: &[&str]) -> Outcome {
    let out = input.with_extension("safetensors");
    let o = run_converter(input, contract, &out);
    let name = input.file_name().unwrap().to_string_lossy().to_string();
    eprintln!(
        "{name}: exit {:?} signal {:?}, {:.2} s CPU, {:.2} s wall, {} MB peak RSS: {}",
        o.code,
        o.signal,
        o.cpu_s,
        o.wall_s,
        o.maxrss_kb / 1024,
        o.stderr
            .lines()
            .next()
            .unwrap_or("")
            .chars()
            .take(300)
            .collect::<String>()
    );
    assert_eq!(o.signal, None, "{name}: killed by a signal\n{}", o.stderr);
    assert_eq!(
        o.code,
        Some(1),
        "{name}: not the error status\n{}",
        o.stderr
    );
    assert!(
        o.stderr.starts_with("weights_convert: error: ") && o.stderr.contains(&name),
        "{name}: the error does not name the file:\n{}",
        o.stderr
    );
    for n in needles {
        assert!(o.stderr.contains(n), "{name}: `{n}` not in:\n{}", o.stderr);
    }
    assert!(
        o.cpu_s < CPU_BUDGET_S,
        "{name}: {:.2} s of CPU (budget {CPU_BUDGET_S} s)",
        o.cpu_s
    );
    assert!(o.wall_s < WALL_GUARD_S, "{name}: {:.1} s wall", o.wall_s);
    assert!(o.maxrss_kb > 0, "{name}: no rusage");
    assert!(
        o.maxrss_kb < RSS_BUDGET_KB,
        "{name}: peak RSS {} MB (budget 256 MB)",
        o.maxrss_kb / 1024
    );
    assert!(!out.exists(), "{name}: an output was written");
    o
}

fn zip_with_pickle(dir: &Path, name: &str, pkl: &[u8], storages: &[(String, Vec<u8>)]) -> PathBuf {
    let p = dir.join(name);
    write_zip(&p, "archive", pkl, storages);
    p
}

/// A legacy-format file: magic number, protocol version, sys_info, then `body` (raw pickles and
/// storage records).
fn legacy(sys_little_endian: bool, body: &[u8]) -> Vec<u8> {
    let mut bytes = vec![
        0x80, 2, 0x8a, 10, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.',
    ];
    bytes.extend(Pickle::new().op(b"M").op(&1001u16.to_le_bytes()).stop());
    bytes.extend(
        Pickle::new()
            .op(b"}")
            .str("little_endian")
            .op(&[if sys_little_endian { 0x88 } else { 0x89 }])
            .op(b"s")
            .stop(),
    );
    bytes.extend_from_slice(body);
    bytes
}

// ---------------------------------------------------------------- pickle structure

/// The issue's 10 bytes: a list that contains itself, in a tuple, used as a persistent id. The
/// old error message formatted it with the derived `Debug` and recursed until the stack overflowed.
const SELF_LIST_PID: &[u8] = b"\x80\x02]q\x00h\x00a\x85Q.";

#[test]
fn a_self_containing_persistent_id() {
    let dir = tempfile::tempdir().unwrap();
    // as the whole file (read as a legacy pickle) and as a zip's data.pkl
    let raw = dir.path().join("selfref.pth");
    std::fs::write(&raw, SELF_LIST_PID).unwrap();
    assert_refused(&raw, None, &["persistent id"]);
    let z = zip_with_pickle(dir.path(), "selfref_zip.pth", SELF_LIST_PID, &[]);
    assert_refused(
        &z,
        None,
        &[
            "archive/data.pkl",
            "unsupported persistent id ([[[<1 item(s)>]]])",
        ],
    );
}

#[test]
fn a_million_nested_tuples() {
    let dir = tempfile::tempdir().unwrap();
    let mut pkl = vec![0x80, 2, b'N'];
    pkl.extend(std::iter::repeat_n(0x85u8, 1_000_000));
    pkl.push(b'.');
    let z = zip_with_pickle(dir.path(), "nested.pth", &pkl, &[]);
    assert_refused(
        &z,
        None,
        &["archive/data.pkl", "nesting depth budget (256)"],
    );
    let raw = dir.path().join("nested_legacy.pth");
    std::fs::write(&raw, &pkl).unwrap();
    assert_refused(&raw, None, &["nesting depth budget (256)"]);
}

/// Lists linked top-down (`a.append(b)` before `b.append(c)`) end up deeper than the depth
/// recorded when they were built: nothing may walk them recursively (drop, messages).
#[test]
fn a_chain_of_lists_deepened_after_nesting() {
    let dir = tempfile::tempdir().unwrap();
    let n = 60_000u32;
    let mut p = Pickle::new();
    // lists 0..n in the memo, then list[i].append(list[i+1]) for every i
    for i in 0..n {
        p.op(b"]r").op(&i.to_le_bytes()).op(b"0");
    }
    for i in 0..n - 1 {
        p.op(b"j").op(&i.to_le_bytes());
        p.op(b"j").op(&(i + 1).to_le_bytes());
        p.op(b"a0");
    }
    // then use list 0 as a persistent id, and as a dict key
    p.op(b"j").op(&0u32.to_le_bytes()).op(&[0x85]).op(b"Q");
    let z = zip_with_pickle(dir.path(), "deep_lists.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["unsupported persistent id"]);

    let mut p = Pickle::new();
    for i in 0..n {
        p.op(b"]r").op(&i.to_le_bytes()).op(b"0");
    }
    for i in 0..n - 1 {
        p.op(b"j").op(&i.to_le_bytes());
        p.op(b"j").op(&(i + 1).to_le_bytes());
        p.op(b"a0");
    }
    p.op(b"}").op(b"j").op(&0u32.to_le_bytes()).op(b"Ns");
    let z = zip_with_pickle(dir.path(), "deep_list_key.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["a list as a dict key"]);
}

#[test]
fn deeply_nested_dict_keys() {
    // `key_eq` compared tuple keys recursively; keys now hash, and at most 64 nodes
    let dir = tempfile::tempdir().unwrap();
    let mut p = Pickle::new();
    p.op(b"}");
    for _ in 0..2 {
        p.op(b"N");
        p.op(&[0x85; 200]);
        p.op(b"Ns");
    }
    let z = zip_with_pickle(dir.path(), "nested_keys.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["dict key with more than 64 nodes"]);
}

#[test]
fn a_cyclic_meta_is_read_bounded() {
    // {"meta": L (L contains itself and a dict containing L), "state_dict": {}}: meta is turned
    // into plain data with bounded depth; the empty state_dict then does not match the contract
    let dir = tempfile::tempdir().unwrap();
    let mut p = Pickle::new();
    p.op(b"}")
        .str("meta")
        .op(b"]q\x00h\x00a}")
        .str("l")
        .op(b"h\x00sa");
    p.op(b"s").str("state_dict").op(b"}s");
    let z = zip_with_pickle(dir.path(), "cyclic_meta.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["0 unexpected", "missing"]);
}

#[test]
fn a_quadratic_dict_decodes_in_linear_time() {
    // 200k distinct keys: a linear scan per SETITEM took 1.7 s for 40k, so ~40 s here
    let dir = tempfile::tempdir().unwrap();
    let mut p = Pickle::new();
    p.op(b"}(");
    for i in 0..200_000u32 {
        p.str(&format!("key{i}")).op(b"J").op(&i.to_le_bytes());
    }
    p.op(b"u");
    let z = zip_with_pickle(dir.path(), "big_dict.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["no `state_dict`", "key0, key1"]);
}

#[test]
fn pickle_budgets_stop_opcode_and_value_floods() {
    let dir = tempfile::tempdir().unwrap();
    // 12M cheap opcodes (push None, pop): the opcode budget (10M) stops it
    let mut pkl = vec![0x80, 2];
    pkl.extend(std::iter::repeat_n(*b"N0", 6_000_000).flatten());
    pkl.extend(b"N.");
    let z = zip_with_pickle(dir.path(), "opcodes.pth", &pkl, &[]);
    assert_refused(&z, None, &["opcodes budget (10000000)"]);
    // one big list appended to a list over and over through the memo: each APPEND stores one
    // value, each `set(big)` copies it whole
    let mut p = Pickle::new();
    p.op(b"(");
    for i in 0..1000u32 {
        p.op(b"J").op(&i.to_le_bytes());
    }
    p.op(b"lq\x00");
    p.op(b"]");
    for _ in 0..100_000 {
        p.global("builtins", "set")
            .op(b"h\x00")
            .op(&[0x85])
            .op(b"Ra");
    }
    let z = zip_with_pickle(dir.path(), "copies.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["stored values budget (500000)"]);
    // a 1 MB string referenced from the memo and re-encoded by `_codecs.encode` again and again
    let mut p = Pickle::new();
    p.str(&"x".repeat(1 << 20)).op(b"q\x01");
    p.str("latin1").op(b"q\x02").op(b"]");
    for _ in 0..100 {
        p.op(b"c_codecs\nencode\nh\x01h\x02").op(&[0x86]).op(b"Ra");
    }
    let z = zip_with_pickle(dir.path(), "reencode.pth", &p.stop(), &[]);
    assert_refused(&z, None, &["decoded bytes budget (33554432)"]);
}

// ---------------------------------------------------------------- zip archives

/// CRC-32 (IEEE), bitwise: only small entries are hashed here.
fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xedb8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A stored (uncompressed) zip written by hand: `entries` in order, then central-directory
/// records for them and for each `aliases` (name, index of the entry whose data it reuses).
fn raw_zip(entries: &[(&str, &[u8])], aliases: &[(&str, usize)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut offsets = Vec::new();
    for (name, data) in entries {
        offsets.push(out.len() as u32);
        out.extend(0x0403_4b50u32.to_le_bytes());
        out.extend([20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // version, flags, method, time, date
        out.extend(crc32(data).to_le_bytes());
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((name.len() as u16).to_le_bytes());
        out.extend(0u16.to_le_bytes());
        out.extend(name.as_bytes());
        out.extend(*data);
    }
    let cd_start = out.len() as u32;
    let records: Vec<(&str, usize)> = entries
        .iter()
        .enumerate()
        .map(|(i, (n, _))| (*n, i))
        .chain(aliases.iter().copied())
        .collect();
    for (name, i) in &records {
        let data = entries[*i].1;
        out.extend(0x0201_4b50u32.to_le_bytes());
        out.extend([20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // made by, needed, flags, method, time, date
        out.extend(crc32(data).to_le_bytes());
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((name.len() as u16).to_le_bytes());
        out.extend([0u8; 12]); // extra, comment, disk, internal attributes, external (4)
        out.extend(offsets[*i].to_le_bytes());
        out.extend(name.as_bytes());
    }
    let cd_len = out.len() as u32 - cd_start;
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0u8; 4]);
    out.extend((records.len() as u16).to_le_bytes());
    out.extend((records.len() as u16).to_le_bytes());
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_start.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out
}

/// Sets the declared uncompressed size of entry `name` (local header and central directory).
fn patch_declared_size(zip: &mut [u8], name: &str, size: u32) {
    let mut patched = 0;
    let mut i = 0;
    while i + 46 <= zip.len() {
        let sig = u32::from_le_bytes(zip[i..i + 4].try_into().unwrap());
        let (size_at, name_len_at, name_at) = match sig {
            0x0403_4b50 => (i + 22, i + 26, i + 30),
            0x0201_4b50 => (i + 24, i + 28, i + 46),
            _ => {
                i += 1;
                continue;
            }
        };
        let n = u16::from_le_bytes(zip[name_len_at..name_len_at + 2].try_into().unwrap()) as usize;
        if zip.get(name_at..name_at + n) == Some(name.as_bytes()) {
            zip[size_at..size_at + 4].copy_from_slice(&size.to_le_bytes());
            patched += 1;
        }
        i += 4;
    }
    assert_eq!(patched, 2, "{name}: local header and central record");
}

/// A zip whose entry `inflated` is `size` bytes of zeros, deflated (about 1000:1), written in
/// chunks so that neither this process nor the file holds it whole.
fn deflate_bomb(path: &Path, pkl: &[u8], inflated: &str, size: usize) {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let stored =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let deflated =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    if !inflated.ends_with("data.pkl") {
        z.start_file("archive/data.pkl", stored).unwrap();
        z.write_all(pkl).unwrap();
    }
    z.start_file(inflated, deflated).unwrap();
    let chunk = vec![0u8; 1 << 20];
    for _ in 0..size >> 20 {
        z.write_all(&chunk).unwrap();
    }
    z.start_file("archive/version", stored).unwrap();
    z.write_all(b"3\n").unwrap();
    z.finish().unwrap();
}

fn one_tensor_pickle(shape: &[usize]) -> Vec<u8> {
    let t = CraftTensor::f32("w", "0", shape);
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict")
        .op(b")R(")
        .str("w")
        .tensor(&t)
        .op(b"u");
    p.stop()
}

#[test]
fn zip_bombs_stop_at_the_budgets() {
    let dir = tempfile::tempdir().unwrap();
    let gib = 1 << 30;
    // a storage inflating to 1 GiB from about 1 MB (1000:1), its size declared honestly
    let p = dir.path().join("bomb_storage.pth");
    deflate_bomb(&p, &one_tensor_pickle(&[gib / 4]), "archive/data/0", gib);
    let len = std::fs::metadata(&p).unwrap().len();
    assert!(len < 2 << 20, "{len}");
    assert_refused(
        &p,
        None,
        &[
            "zip entry `archive/data/0` declares 1073741824 bytes",
            "materialised-bytes budget",
        ],
    );
    // the same with the header lying (4 KiB declared): inflating stops just past 4 KiB
    let mut bytes = std::fs::read(&p).unwrap();
    patch_declared_size(&mut bytes, "archive/data/0", 4096);
    let p = dir.path().join("bomb_lying.pth");
    std::fs::write(&p, &bytes).unwrap();
    assert_refused(
        &p,
        None,
        &["entry `archive/data/0` inflates to more than 4096 bytes, its header declares 4096"],
    );
    // the pickle itself as the bomb
    let p = dir.path().join("bomb_pickle.pth");
    deflate_bomb(&p, &[], "archive/data.pkl", 512 << 20);
    assert_refused(
        &p,
        None,
        &["zip entry `archive/data.pkl` declares 536870912 bytes"],
    );
}

#[test]
fn a_header_declaring_4_gib_reserves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let pkl = one_tensor_pickle(&[2]);
    let mut bytes = raw_zip(
        &[
            ("archive/data.pkl", &pkl),
            ("archive/data/0", &[0u8; 8]),
            ("archive/version", b"3\n"),
        ],
        &[],
    );
    patch_declared_size(&mut bytes, "archive/data.pkl", 0xffff_fff0);
    let p = dir.path().join("declares_4gib.pth");
    std::fs::write(&p, &bytes).unwrap();
    assert_refused(
        &p,
        None,
        &[
            "zip entry `archive/data.pkl` declares 4294967280 bytes",
            "zip-entry budget",
        ],
    );
    // declared just under the entry budget but above the materialised one
    patch_declared_size(&mut bytes, "archive/data.pkl", 1 << 30);
    std::fs::write(&p, &bytes).unwrap();
    assert_refused(&p, None, &["materialised-bytes budget"]);
    // declared a little larger than it is: an error, not a short read
    patch_declared_size(&mut bytes, "archive/data.pkl", pkl.len() as u32 + 1);
    std::fs::write(&p, &bytes).unwrap();
    assert_refused(
        &p,
        None,
        &[&format!(
            "inflates to only {} bytes, its header declares {}",
            pkl.len(),
            pkl.len() + 1
        )],
    );
}

#[test]
fn overlapping_and_duplicate_zip_entries() {
    let dir = tempfile::tempdir().unwrap();
    let t0 = CraftTensor::f32("a", "0", &[2]);
    let t1 = CraftTensor::f32("b", "1", &[2]);
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict").op(b")R(");
    p.str("a").tensor(&t0).str("b").tensor(&t1).op(b"u");
    let pkl = p.stop();
    let data = [0u8; 8];
    // `archive/data/1` is a second name for the bytes of `archive/data/0`
    let bytes = raw_zip(
        &[
            ("archive/data.pkl", &pkl),
            ("archive/data/0", &data),
            ("archive/version", b"3\n"),
        ],
        &[("archive/data/1", 1)],
    );
    let p = dir.path().join("overlap.pth");
    std::fs::write(&p, &bytes).unwrap();
    assert_refused(
        &p,
        None,
        &["`archive/data/0`", "`archive/data/1`", "overlap"],
    );
    // the same name twice (two different entries)
    let bytes = raw_zip(
        &[
            ("archive/data.pkl", &pkl),
            ("archive/data/0", &data),
            ("archive/data/0", &data),
            ("archive/version", b"3\n"),
        ],
        &[],
    );
    let p = dir.path().join("duplicate.pth");
    std::fs::write(&p, &bytes).unwrap();
    assert_refused(&p, None, &["zip entry `archive/data/0` appears twice"]);
    // the hand-written layout itself is read (so the refusals above are about the overlap)
    let bytes = raw_zip(
        &[
            ("archive/data.pkl", &pkl),
            ("archive/data/0", &data),
            ("archive/data/1", &data),
            ("archive/version", b"3\n"),
        ],
        &[],
    );
    let p = dir.path().join("fine.pth");
    std::fs::write(&p, &bytes).unwrap();
    let ck = weights_convert::read_checkpoint(&p).unwrap();
    assert_eq!(ck.tensors.len(), 2);
}

#[test]
fn a_truncated_zip() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.pth");
    let tensors: Vec<CraftTensor> = (0..20)
        .map(|i| CraftTensor::f32(&format!("t{i}"), &i.to_string(), &[64, 64]))
        .collect();
    write_checkpoint(&good, &tensors, true);
    let bytes = std::fs::read(&good).unwrap();
    for (i, cut) in [bytes.len() / 2, bytes.len() - 30, 100]
        .into_iter()
        .enumerate()
    {
        let p = dir.path().join(format!("truncated{i}.pth"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        assert_refused(&p, None, &["truncated"]);
    }
}

// ---------------------------------------------------------------- tensors

#[test]
fn a_storage_shorter_than_its_view() {
    let dir = tempfile::tempdir().unwrap();
    let z = zip_with_pickle(
        dir.path(),
        "short_storage.pth",
        &one_tensor_pickle(&[100]),
        &[("0".into(), vec![0u8; 40])],
    );
    assert_refused(
        &z,
        None,
        &[
            "tensor `w`",
            "storage `archive/data/0` holds 40 bytes, the tensor needs 400",
        ],
    );
}

#[test]
fn a_big_endian_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big_endian.pth");
    let f = std::fs::File::create(&p).unwrap();
    let mut z = zip::ZipWriter::new(f);
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", opts).unwrap();
    z.write_all(&one_tensor_pickle(&[2])).unwrap();
    z.start_file("archive/byteorder", opts).unwrap();
    z.write_all(b"big").unwrap();
    z.start_file("archive/data/0", opts).unwrap();
    z.write_all(&[0u8; 8]).unwrap();
    z.finish().unwrap();
    assert_refused(
        &p,
        None,
        &["`archive/byteorder` says \"big\"", "little-endian"],
    );
    let p = dir.path().join("big_endian_legacy.pth");
    std::fs::write(&p, legacy(false, &Pickle::new().op(b"}").stop())).unwrap();
    assert_refused(&p, None, &["saved big-endian"]);
}

/// `OrderedDict` of `n` tensors `k<i>`, all views of storage "0" (built once, then from the memo).
fn many_views_pickle(n: usize, shape: &[usize], stride: &[usize]) -> Vec<u8> {
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict").op(b")R(");
    for i in 0..n {
        p.str(&format!("k{i}"));
        p.global("torch._utils", "_rebuild_tensor_v2").mark();
        if i == 0 {
            p.mark()
                .str("storage")
                .global("torch", "FloatStorage")
                .str("0")
                .str("cpu")
                .int(4096);
            p.op(b"tQr").op(&0u32.to_le_bytes());
        } else {
            p.op(b"j").op(&0u32.to_le_bytes());
        }
        p.int(0).ints(shape).ints(stride).op(&[0x89]);
        p.global("collections", "OrderedDict").op(b")R");
        p.op(b"tR");
    }
    p.op(b"u");
    p.stop()
}

#[test]
fn many_keys_broadcasting_one_storage() {
    // 15k keys, each a 512x512 view (stride 0) of one 16 KiB storage: 15 GB asked for by a 2 MB
    // file; each view alone passed the old per-tensor check
    let dir = tempfile::tempdir().unwrap();
    let pkl = many_views_pickle(15_000, &[512, 512], &[0, 1]);
    assert!(pkl.len() < 4 << 20, "{}", pkl.len());
    let z = zip_with_pickle(
        dir.path(),
        "broadcast.pth",
        &pkl,
        &[("0".into(), vec![0u8; 16 << 10])],
    );
    assert_refused(
        &z,
        None,
        &["needs 1048576 bytes", "materialised-bytes budget"],
    );
}

#[test]
fn huge_declared_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let storage = [("0".to_string(), vec![0u8; 16])];
    // a shape whose product overflows
    let big = i32::MAX as usize;
    let pkl = many_views_pickle(1, &[big, big, big], &[0, 0, 0]);
    let z = zip_with_pickle(dir.path(), "overflow_shape.pth", &pkl, &storage);
    assert_refused(&z, None, &["tensor `k0`", "overflows"]);
    // 2^40 elements viewing one value
    let pkl = many_views_pickle(1, &[1 << 20, 1 << 20], &[0, 0]);
    let z = zip_with_pickle(dir.path(), "huge_shape.pth", &pkl, &storage);
    assert_refused(
        &z,
        None,
        &[
            "tensor `k0` (shape [1048576, 1048576]",
            "materialised-bytes budget",
        ],
    );
    // the same with honest strides: the storage is too short
    let pkl = many_views_pickle(1, &[1 << 20, 1 << 20], &[1 << 20, 1]);
    let z = zip_with_pickle(dir.path(), "huge_dense.pth", &pkl, &storage);
    assert_refused(
        &z,
        None,
        &[
            "tensor `k0`",
            "holds 16 bytes, the tensor needs 4398046511104",
        ],
    );
    // 65 dimensions
    let pkl = many_views_pickle(1, &[1; 65], &[1; 65]);
    let z = zip_with_pickle(dir.path(), "rank65.pth", &pkl, &storage);
    assert_refused(&z, None, &["65 dimensions (at most 64)"]);
}

#[test]
fn nan_and_inf_weights_are_refused_by_key() {
    let dir = tempfile::tempdir().unwrap();
    let contract = dir.path().join("keys.tsv");
    std::fs::write(&contract, "a.weight\t[2, 3]\nb.bias\t[3]\nc.bias\t[3]\n").unwrap();
    let tensors = [
        CraftTensor::f32("a.weight", "0", &[2, 3]),
        CraftTensor::f32("b.bias", "1", &[3]),
        CraftTensor::f32("c.bias", "2", &[3]),
    ];
    let pkl = support::state_dict_pickle(&tensors, true);
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let storages = |b: &[f32]| {
        vec![
            ("0".to_string(), f32s(&[0.5, 1.0, -2.0, 3.0, 0.0, 1e-3])),
            ("1".to_string(), f32s(b)),
            ("2".to_string(), f32s(&[1.0, 2.0, 3.0])),
        ]
    };
    let z = zip_with_pickle(
        dir.path(),
        "nan.pth",
        &pkl,
        &storages(&[1.0, f32::NAN, f32::INFINITY]),
    );
    let o = assert_refused(
        &z,
        Some(&contract),
        &[
            "1 tensor(s) hold NaN or infinite values",
            "b.bias: 2 of 3 value(s), the first at element 1 (NaN)",
        ],
    );
    assert!(
        !o.stderr.contains("a.weight") && !o.stderr.contains("c.bias"),
        "{}",
        o.stderr
    );
    let z = zip_with_pickle(
        dir.path(),
        "neg_inf.pth",
        &pkl,
        &storages(&[1.0, 2.0, f32::NEG_INFINITY]),
    );
    assert_refused(
        &z,
        Some(&contract),
        &["b.bias: 1 of 3 value(s), the first at element 2 (-inf)"],
    );
    // and the finite file converts (the contract and layout are right)
    let z = zip_with_pickle(dir.path(), "finite.pth", &pkl, &storages(&[1.0, 2.0, 3.0]));
    let out = dir.path().join("finite.safetensors");
    let o = run_converter(&z, Some(&contract), &out);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    assert!(out.exists());
}

// ---------------------------------------------------------------- the in-memory API

#[test]
fn convert_to_bytes_writes_nothing_and_matches_convert() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("model.pth");
    let tensors = [
        CraftTensor::f32("a.weight", "0", &[2, 3]),
        CraftTensor::f32("b.bias", "1", &[3]),
    ];
    write_checkpoint(&src, &tensors, true);
    let c = weights_convert::Contract::parse("m", "m", "a.weight\t[2, 3]\nb.bias\t[3]\n").unwrap();
    let (bytes, summary) = weights_convert::convert_to_bytes(&src, &c).unwrap();
    assert_eq!(summary.output, None);
    assert_eq!(summary.tensors, 2);
    let entries: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(entries.len(), 1, "nothing written beside the input");
    let out = dir.path().join("model.safetensors");
    let s2 = weights_convert::convert(&src, &c, &out).unwrap();
    assert_eq!(s2.output.as_deref(), Some(out.as_path()));
    // the same file as convert writes (up to the order of the metadata, a HashMap)
    let written = std::fs::read(&out).unwrap();
    assert_eq!(written.len(), bytes.len());
    let (_, h1) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let (_, h2) = safetensors::SafeTensors::read_metadata(&written).unwrap();
    assert_eq!(h1.metadata(), h2.metadata());
    let tail = |b: &[u8]| b[b.len() - 36..].to_vec();
    assert_eq!(tail(&bytes), tail(&written), "tensor data");
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor("b.bias").unwrap();
    let got: Vec<f32> = v
        .data()
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(got, [1.0, 1.5, 2.0]);
    // and the same refusals
    let bad = dir.path().join("bad.pth");
    std::fs::write(&bad, SELF_LIST_PID).unwrap();
    let err = weights_convert::convert_to_bytes(&bad, &c).unwrap_err();
    assert!(err.to_string().contains("bad.pth"), "{err}");
}

#[test]
fn the_temporary_file_never_follows_a_planted_symlink() {
    // the old writer opened `.<name>.tmp-<pid>` with File::create: a symlink planted under that
    // name made it truncate and write the link's target
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("model.pth");
    let tensors = [CraftTensor::f32("a.weight", "0", &[2, 3])];
    write_checkpoint(&src, &tensors, false);
    let c = weights_convert::Contract::parse("m", "m", "a.weight\t[2, 3]\n").unwrap();
    let victim = dir.path().join("victim");
    std::fs::write(&victim, b"precious").unwrap();
    let out = dir.path().join("out.safetensors");
    // links under the old scheme's names, for this process and the pids that follow it
    let me = std::process::id();
    for pid in me..me + 2000 {
        let link = dir.path().join(format!(".out.safetensors.tmp-{pid}"));
        let _ = std::os::unix::fs::symlink(&victim, link);
    }
    let o = run_converter(
        &src,
        Some(&write_tsv(dir.path(), "a.weight\t[2, 3]\n")),
        &out,
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    weights_convert::convert(&src, &c, &out).unwrap();
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
    assert!(safetensors::SafeTensors::deserialize(&std::fs::read(&out).unwrap()).is_ok());
    // no temporary left behind
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(".out.safetensors.") && !n.contains(".tmp-"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

fn write_tsv(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("contract.tsv");
    std::fs::write(&p, text).unwrap();
    p
}
