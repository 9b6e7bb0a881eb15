//! A seeded mutation fuzz campaign (stable Rust, no external fuzzer) over the pickle decoder and
//! the zip / legacy `.pth` readers. Valid seed files (the real torch fixtures and crafted ones) are
//! mutated: bytes, bits, opcodes, little-endian lengths, duplicated / deleted / spliced ranges,
//! truncation; for zips also structurally (an entry's content mutated and the archive rebuilt
//! with valid CRCs, entries renamed, dropped, repeated, deflated). Each case runs under
//! `catch_unwind` and must: not panic, take under 2 s, and end in `Ok` or an error whose message
//! names the file. Case `i` of a seed is always the same input (one generator per case).
//!
//! The normal test run does a smoke run of a few seconds. A long campaign:
//!
//! ```text
//! HLCF_FUZZ_CASES=1000000 HLCF_FUZZ_SEED=1 CARGO_TARGET_DIR=/var/cache/hlcf/target-wc \
//!   nice -n 10 cargo test --release -p hlcf-weights-convert --test fuzz -- --nocapture
//! ```
//!
//! (`HLCF_FUZZ_CASES` is per target; `HLCF_FUZZ_CRASH_DIR=dir` keeps the failing inputs.)

mod support;

use std::io::{Read, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use support::{state_dict_pickle, CraftTensor, Pickle};
use weights_convert::pickle;
use weights_convert::{check, read_checkpoint_bytes, Contract, Model, ReadOptions};

/// Generous for a loaded machine: the budgets keep every case far below it.
const CASE_TIME: Duration = Duration::from_secs(2);
/// Inputs are capped so that repeated duplication cannot grow them without bound.
const MAX_LEN: usize = 1 << 20;

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().map(|v| {
        v.trim()
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a number"))
    })
}

fn cases(smoke: u64) -> u64 {
    env_u64("HLCF_FUZZ_CASES").unwrap_or(smoke)
}

fn seed() -> u64 {
    env_u64("HLCF_FUZZ_SEED").unwrap_or(1)
}

fn fixture(name: &str) -> PathBuf {
    testdata::package_dir().join("tests/fixtures").join(name)
}

/// The entries of a zip, in order.
fn zip_entries(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut a = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    (0..a.len())
        .map(|i| {
            let mut f = a.by_index(i).unwrap();
            let mut buf = Vec::new();
            f.read_to_end(&mut buf).unwrap();
            (f.name().to_string(), buf)
        })
        .collect()
}

fn build_zip(entries: &[(String, Vec<u8>)], deflate: &[bool]) -> Vec<u8> {
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for (i, (name, data)) in entries.iter().enumerate() {
        let method = if deflate.get(i).copied().unwrap_or(false) {
            zip::CompressionMethod::Deflated
        } else {
            zip::CompressionMethod::Stored
        };
        let opts = zip::write::FileOptions::default().compression_method(method);
        // the writer refuses nothing we build here but a duplicate name: keep the archive anyway
        if z.start_file(name.clone(), opts).is_ok() {
            z.write_all(data).unwrap();
        }
    }
    z.finish().unwrap().into_inner()
}

/// Small crafted checkpoints (zip entries) besides the real fixtures.
fn crafted_zips() -> Vec<Vec<(String, Vec<u8>)>> {
    let f32s = |n: usize| -> Vec<u8> {
        (0..n)
            .flat_map(|i| (i as f32 * 0.25 - 1.0).to_le_bytes())
            .collect()
    };
    let mut out = Vec::new();
    for wrapped in [false, true] {
        let tensors = [
            CraftTensor::f32("a.weight", "0", &[2, 3]),
            CraftTensor::f32("b.bias", "1", &[3]),
        ];
        out.push(vec![
            (
                "archive/data.pkl".to_string(),
                state_dict_pickle(&tensors, wrapped),
            ),
            ("archive/byteorder".to_string(), b"little".to_vec()),
            ("archive/data/0".to_string(), f32s(6)),
            ("archive/data/1".to_string(), f32s(3)),
            ("archive/version".to_string(), b"3\n".to_vec()),
        ]);
    }
    // a strided (transposed) view and a broadcast one sharing a storage
    let mut t = CraftTensor::f32("w", "0", &[3, 2]);
    t.stride = vec![1, 3];
    let mut b = CraftTensor::f32("b", "0", &[4, 2]);
    b.stride = vec![0, 1];
    b.numel = 6;
    out.push(vec![
        (
            "archive/data.pkl".to_string(),
            state_dict_pickle(&[t, b], true),
        ),
        ("archive/data/0".to_string(), f32s(6)),
        ("archive/version".to_string(), b"3\n".to_vec()),
    ]);
    out
}

/// Pickles exercising the opcodes the fixtures do not: sets, bytes, inert classes, NEWOBJ,
/// text opcodes, memo forms, persistent ids.
fn crafted_pickles() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    let mut p = Pickle::new();
    p.op(b"}(")
        .str("set")
        .global("builtins", "set")
        .op(b"](K\x01K\x02e")
        .op(&[0x85])
        .op(b"R");
    p.str("fs")
        .global("builtins", "frozenset")
        .op(b")")
        .op(&[0x85])
        .op(b"R");
    p.str("b")
        .global("_codecs", "encode")
        .str("\u{e9}t\u{e9}")
        .str("latin1")
        .op(&[0x86])
        .op(b"R");
    p.str("np")
        .global("numpy.core.multiarray", "scalar")
        .op(b"N")
        .op(&[0x85])
        .op(b"R");
    p.str("obj")
        .global("copyreg", "_reconstructor")
        .global("builtins", "object")
        .op(b"N")
        .op(&[0x86]);
    p.op(b"R}").str("x").op(b"K\x05sb");
    p.str("hb")
        .global("mmengine.logging.history_buffer", "HistoryBuffer")
        .op(b")")
        .op(&[0x81]);
    p.str("t")
        .op(b"(I01\nI00\nI42\nG?\xf0\x00\x00\x00\x00\x00\x00\x8a\x09")
        .op(&[1; 9])
        .op(b"tp7\n");
    p.str("t2").op(b"g7\n");
    p.str("long").op(b"\x8a\x02\xff\x7f").op(b"u");
    v.push(p.stop());
    let t = CraftTensor::f32("w", "0", &[2, 2]);
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict").op(b")R(").str("w");
    p.global("torch._utils", "_rebuild_parameter")
        .mark()
        .tensor(&t)
        .op(&[0x88])
        .global("collections", "OrderedDict")
        .op(b")Rt")
        .op(b"R");
    p.op(b"q\x05").str("w2").op(b"h\x05u");
    v.push(p.stop());
    v
}

/// A legacy file: magic, protocol, sys_info, the state_dict, its storage keys, the records.
fn crafted_legacy() -> Vec<u8> {
    let mut bytes = vec![
        0x80, 2, 0x8a, 10, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.',
    ];
    bytes.extend(Pickle::new().op(b"M").op(&1001u16.to_le_bytes()).stop());
    bytes.extend(
        Pickle::new()
            .op(b"}")
            .str("little_endian")
            .op(&[0x88])
            .op(b"s")
            .stop(),
    );
    let t = CraftTensor::f32("w", "k0", &[2, 2]);
    let mut p = Pickle::new();
    p.global("collections", "OrderedDict").op(b")R(").str("w");
    p.global("torch._utils", "_rebuild_tensor").mark();
    p.mark()
        .str("storage")
        .global("torch", "FloatStorage")
        .str("k0")
        .str("cpu")
        .int(4)
        .op(b"N")
        .op(b"t")
        .op(b"Q");
    p.int(0).ints(&t.shape).ints(&t.stride).op(b"tRu");
    bytes.extend(p.stop());
    bytes.extend(Pickle::new().op(b"]").str("k0").op(b"a").stop());
    bytes.extend(4u64.to_le_bytes());
    bytes.extend((0..4).flat_map(|i| (i as f32).to_le_bytes()));
    bytes
}

const OPCODES: &[u8] = b"()0125NIJKMGXBCQRabcdeghjlpqrstu}]\x80\x81\x85\x86\x87\x88\x89\x8a\x8b\x8c\x8d\x8e\x8f\x90\x91\x92\x93\x94\x95\x96.";
const INTERESTING_U32: &[u32] = &[
    0,
    1,
    2,
    7,
    8,
    0x7f,
    0x80,
    0xff,
    0x100,
    0xffff,
    0x1_0000,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_fff0,
    0xffff_ffff,
    1 << 30,
    1 << 20,
];

/// A few stacked mutations of a byte string.
fn mutate_bytes(rng: &mut StdRng, b: &mut Vec<u8>, other: &[u8]) {
    let n = match rng.random_range(0..16) {
        0 => rng.random_range(5..17),
        _ => rng.random_range(1..4),
    };
    for _ in 0..n {
        let len = b.len();
        let pos = if len == 0 {
            0
        } else {
            rng.random_range(0..len)
        };
        match rng.random_range(0..12) {
            0 if len > 0 => b[pos] ^= 1 << rng.random_range(0..8),
            1 if len > 0 => b[pos] = rng.random(),
            2 if len > 0 => b[pos] = OPCODES[rng.random_range(0..OPCODES.len())],
            3 => {
                let k = rng.random_range(1..9);
                for _ in 0..k {
                    let x = if rng.random_bool(0.5) {
                        OPCODES[rng.random_range(0..OPCODES.len())]
                    } else {
                        rng.random()
                    };
                    b.insert(pos.min(b.len()), x);
                }
            }
            4 if len > 0 => {
                let k = rng.random_range(1..65).min(len - pos);
                b.drain(pos..pos + k);
            }
            5 if len > 0 && len < MAX_LEN => {
                // duplicate a range somewhere (repeats structure: opcodes, records, headers)
                let k = rng.random_range(1..=(len - pos).min(4096));
                let chunk = b[pos..pos + k].to_vec();
                let at = rng.random_range(0..=len);
                b.splice(at..at, chunk);
            }
            6 if len >= 4 => {
                let at = rng.random_range(0..=len - 4);
                let v = INTERESTING_U32[rng.random_range(0..INTERESTING_U32.len())];
                b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
            7 if len >= 8 => {
                let at = rng.random_range(0..=len - 8);
                let v: u64 = match rng.random_range(0..4) {
                    0 => u64::MAX,
                    1 => 1 << 40,
                    2 => rng.random_range(0..1 << 20),
                    _ => rng.random(),
                };
                b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            }
            8 if !other.is_empty() => {
                // splice: our head, another seed's tail
                let from = rng.random_range(0..other.len());
                b.truncate(pos);
                b.extend_from_slice(&other[from..other.len().min(from + 65536)]);
            }
            9 if len > 0 => b.truncate(pos),
            10 => {
                // a memo GET / PUT of a random index
                let op = [b'h', b'q', b'j', b'r'][rng.random_range(0..4)];
                let mut ins = vec![op];
                if op == b'h' || op == b'q' {
                    ins.push(rng.random_range(0..8));
                } else {
                    ins.extend(rng.random_range(0u32..16).to_le_bytes());
                }
                let at = pos.min(b.len());
                b.splice(at..at, ins);
            }
            _ if len > 1 => {
                // swap two bytes
                let q = rng.random_range(0..len);
                b.swap(pos, q);
            }
            _ => b.push(rng.random()),
        }
        b.truncate(MAX_LEN);
    }
}

struct Failure {
    case: u64,
    what: String,
    input: Vec<u8>,
}

/// Runs `cases` mutated inputs through `target`: a panic, a slow case or an `Err(why)` is a
/// failure; `Ok(accepted)` says whether the input was read or cleanly refused. Prints the counts;
/// fails the test with the first failures.
fn campaign(
    name: &str,
    smoke: u64,
    make: impl Fn(&mut StdRng) -> Vec<u8>,
    target: impl Fn(&[u8]) -> Result<bool, String>,
) {
    let cases = cases(smoke);
    let base = seed()
        ^ name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, x| {
            (h ^ x as u64).wrapping_mul(0x100_0000_01b3)
        });
    let crash_dir = std::env::var_os("HLCF_FUZZ_CRASH_DIR").map(PathBuf::from);
    let t0 = Instant::now();
    let mut slowest = Duration::ZERO;
    let mut failures: Vec<Failure> = Vec::new();
    let mut total_failures = 0u64;
    let mut accepted = 0u64;
    for case in 0..cases {
        let mut rng =
            StdRng::seed_from_u64(base.wrapping_add(case.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
        let input = make(&mut rng);
        let t = Instant::now();
        let r = catch_unwind(AssertUnwindSafe(|| target(&input)));
        let dt = t.elapsed();
        slowest = slowest.max(dt);
        let what = match r {
            Ok(Ok(ok)) if dt <= CASE_TIME => {
                accepted += ok as u64;
                continue;
            }
            Ok(Ok(_)) => format!("took {dt:?}"),
            Ok(Err(why)) => why,
            Err(payload) => {
                let m = payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                format!("panic: {m}")
            }
        };
        total_failures += 1;
        if let Some(dir) = &crash_dir {
            let _ = std::fs::create_dir_all(dir);
            let _ = std::fs::write(dir.join(format!("{name}-{}-{case}.bin", seed())), &input);
        }
        if failures.len() < 10 {
            failures.push(Failure { case, what, input });
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "fuzz {name}: {cases} executions in {secs:.1} s ({:.0}/s; {accepted} accepted, the rest \
         refused), slowest {slowest:?}, {} failure(s) (seed {})",
        cases as f64 / secs.max(1e-9),
        total_failures,
        seed()
    );
    if !failures.is_empty() {
        let mut msg = format!("fuzz {name}: {total_failures} failing case(s):\n");
        for f in &failures {
            msg.push_str(&format!(
                "case {}: {}\n  input ({} bytes): {:02x?}\n",
                f.case,
                f.what,
                f.input.len(),
                &f.input[..f.input.len().min(200)]
            ));
        }
        panic!("{msg}");
    }
}

fn pick<'a, T>(rng: &mut StdRng, v: &'a [T]) -> &'a T {
    &v[rng.random_range(0..v.len())]
}

/// The readers' check: `Ok`, or an error naming the file; an accepted checkpoint is also
/// checked against a contract (key, shape and finiteness checks) and its errors must name it.
fn read_target(bytes: &[u8], contract: &Contract) -> Result<bool, String> {
    let name = Path::new("fuzz-case.pth");
    match read_checkpoint_bytes(name, bytes, &ReadOptions::default()) {
        Ok(ck) => {
            if let Err(e) = check(&ck, contract) {
                let msg = e.to_string();
                if !msg.contains("fuzz-case.pth") {
                    return Err(format!("check error without the file name: {msg}"));
                }
            }
            Ok(true)
        }
        Err(e) => {
            let msg = e.to_string();
            if msg.contains("fuzz-case.pth") {
                Ok(false)
            } else {
                Err(format!("error without the file name: {msg}"))
            }
        }
    }
}

fn tiny_contract() -> Contract {
    Model::PointPillarsKitti3Class
        .contract_from_file(fixture("tiny_pointpillars_keys.tsv"))
        .unwrap()
}

fn fixture_zips() -> Vec<Vec<(String, Vec<u8>)>> {
    let mut v: Vec<Vec<(String, Vec<u8>)>> = ["tiny_pointpillars.pth", "tiny_dtypes.pth"]
        .iter()
        .map(|f| zip_entries(&std::fs::read(fixture(f)).unwrap()))
        .collect();
    v.extend(crafted_zips());
    v
}

#[test]
fn fuzz_pickle_decoder() {
    let mut seeds: Vec<Vec<u8>> = fixture_zips()
        .into_iter()
        .flat_map(|z| z.into_iter().filter(|(n, _)| n.ends_with("data.pkl")))
        .map(|(_, d)| d)
        .collect();
    seeds.extend(crafted_pickles());
    seeds.push(std::fs::read(fixture("tiny_pointpillars_legacy.pth")).unwrap()[..4096].to_vec());
    for s in &seeds {
        // each seed decodes (a mutated seed is then the only source of errors)...
        pickle::decode(s, 0, &[])
            .map_err(|e| e.to_string())
            .unwrap();
    }
    // ... but the issue's self-containing persistent id
    seeds.push(b"\x80\x02]q\x00h\x00a\x85Q.".to_vec());
    campaign(
        "pickle",
        20_000,
        |rng| {
            let mut b = pick(rng, &seeds).clone();
            let other = pick(rng, &seeds);
            if !rng.random_bool(0.05) {
                mutate_bytes(rng, &mut b, other);
            }
            b
        },
        |b| {
            let inert = ["mypkg.Thing".to_string()];
            match pickle::decode(b, 0, &inert) {
                Ok(d) => {
                    let s = pickle::describe(&d.value);
                    if s.len() > 64 << 10 {
                        return Err(format!("description of {} bytes", s.len()));
                    }
                    if d.end > b.len() {
                        return Err(format!("ended at {} of {}", d.end, b.len()));
                    }
                    Ok(true)
                }
                Err(e) if e.to_string().is_empty() => Err("empty error".into()),
                Err(_) => Ok(false),
            }
        },
    );
}

#[test]
fn fuzz_zip_bytes() {
    let seeds: Vec<Vec<u8>> = fixture_zips()
        .iter()
        .map(|e| build_zip(e, &[]))
        .chain(
            ["tiny_pointpillars.pth", "tiny_dtypes.pth"]
                .map(|f| std::fs::read(fixture(f)).unwrap()),
        )
        .collect();
    let contract = tiny_contract();
    campaign(
        "zip-bytes",
        2_000,
        |rng| {
            let mut b = pick(rng, &seeds).clone();
            let other = pick(rng, &seeds);
            if !rng.random_bool(0.05) {
                mutate_bytes(rng, &mut b, other);
            }
            b
        },
        |b| read_target(b, &contract),
    );
}

#[test]
fn fuzz_zip_entries() {
    // the archive rebuilt around mutated entries: CRCs stay valid, so the mutations reach the
    // pickle, the storages and the byteorder / version entries
    let seeds = fixture_zips();
    let contract = tiny_contract();
    campaign(
        "zip-entries",
        2_000,
        |rng| {
            let mut entries = pick(rng, &seeds).clone();
            let other = pick(rng, &seeds);
            let k = rng.random_range(1..4);
            for _ in 0..k {
                if entries.is_empty() {
                    break;
                }
                let i = if rng.random_bool(0.5) {
                    entries
                        .iter()
                        .position(|(n, _)| n.ends_with("data.pkl"))
                        .unwrap_or(0)
                } else {
                    rng.random_range(0..entries.len())
                };
                match rng.random_range(0..10) {
                    0 => {
                        entries.remove(i);
                    }
                    1 => {
                        let e = entries[i].clone();
                        entries.push(e);
                    }
                    2 => {
                        // rename to another entry's name (missing / repeated storages)
                        let j = rng.random_range(0..entries.len());
                        entries[i].0 =
                            entries[j].0.clone() + ["", "x", "/"][rng.random_range(0..3)];
                    }
                    3 => {
                        let (n, d) = pick(rng, other).clone();
                        entries.push((n, d));
                    }
                    _ => {
                        let donor = pick(rng, other).1.clone();
                        mutate_bytes(rng, &mut entries[i].1, &donor);
                    }
                }
            }
            let deflate: Vec<bool> = (0..entries.len()).map(|_| rng.random_bool(0.2)).collect();
            build_zip(&entries, &deflate)
        },
        |b| read_target(b, &contract),
    );
}

#[test]
fn fuzz_legacy_files() {
    let seeds = vec![
        std::fs::read(fixture("tiny_pointpillars_legacy.pth")).unwrap(),
        crafted_legacy(),
    ];
    let contract = tiny_contract();
    // both seeds are read (so errors come from the mutations)
    for s in &seeds {
        read_checkpoint_bytes(Path::new("seed.pth"), s, &ReadOptions::default()).unwrap();
    }
    campaign(
        "legacy",
        2_000,
        |rng| {
            let mut b = pick(rng, &seeds).clone();
            let other = pick(rng, &seeds);
            if !rng.random_bool(0.05) {
                mutate_bytes(rng, &mut b, other);
            }
            b
        },
        |b| read_target(b, &contract),
    );
}
