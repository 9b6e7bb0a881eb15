//! `kitti::write_atomic`: exclusive temporary files (never a pre-placed file or symlink), the
//! umask's permissions, atomic replacement, nothing left behind.

use kitti::write_atomic;
use std::path::Path;

/// Files of `dir` whose name ends in `.tmp`.
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect()
}

#[cfg(unix)]
#[test]
fn symlinks_at_predictable_names_are_never_followed() {
    use std::os::unix::fs::symlink;
    let d = tempfile::tempdir().unwrap();
    let victim = d.path().join("victim.txt");
    std::fs::write(&victim, "precious\n").unwrap();
    let out = d.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let target = out.join("000001.txt");
    // The names an attacker could guess: the old `.{name}.{pid}.tmp`, and other plain patterns.
    let pid = std::process::id();
    let guesses = [
        format!(".000001.txt.{pid}.tmp"),
        format!(".000001.txt.{}.tmp", pid + 1),
        ".000001.txt.tmp".to_string(),
        "000001.txt.tmp".to_string(),
        ".000001.txt.0.tmp".to_string(),
    ];
    for g in &guesses {
        symlink(&victim, out.join(g)).unwrap();
    }
    for round in 0..3 {
        write_atomic(&target, format!("result {round}\n").as_bytes()).unwrap();
        assert_eq!(std::fs::read_to_string(&target).unwrap(), format!("result {round}\n"));
    }
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious\n");
    for g in &guesses {
        let m = std::fs::symlink_metadata(out.join(g)).unwrap();
        assert!(m.file_type().is_symlink(), "{g} was replaced");
        assert_eq!(std::fs::read_link(out.join(g)).unwrap(), victim);
    }

    // A symlink at the destination itself is replaced by the new file, not written through.
    let linked = out.join("000002.txt");
    symlink(&victim, &linked).unwrap();
    write_atomic(&linked, b"new\n").unwrap();
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious\n");
    assert!(std::fs::symlink_metadata(&linked).unwrap().file_type().is_file());
    assert_eq!(std::fs::read_to_string(&linked).unwrap(), "new\n");
}

#[cfg(unix)]
#[test]
fn permissions_follow_the_umask() {
    use std::os::unix::fs::PermissionsExt;
    let d = tempfile::tempdir().unwrap();
    // What `File::create` gives here (0666 less the umask), and what write_atomic gives.
    let plain = d.path().join("plain.txt");
    std::fs::write(&plain, "x").unwrap();
    let atomic = d.path().join("atomic.txt");
    write_atomic(&atomic, b"x").unwrap();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&atomic), mode(&plain), "write_atomic {:o}, File::create {:o}", mode(&atomic), mode(&plain));
    // Replacing a 0600 file gives the umask's mode too (tempfile's own default is 0600).
    std::fs::set_permissions(&atomic, std::fs::Permissions::from_mode(0o600)).unwrap();
    write_atomic(&atomic, b"y").unwrap();
    assert_eq!(mode(&atomic), mode(&plain));
}

#[test]
fn concurrent_writers_never_mix_and_leave_nothing() {
    // With one temporary name per process, two threads would truncate each other's file.
    let d = tempfile::tempdir().unwrap();
    let target = d.path().join("summary.json");
    std::thread::scope(|s| {
        for t in 0..8 {
            let target = &target;
            s.spawn(move || {
                for k in 0..40 {
                    let body = format!("{t} {k} ").repeat(2000);
                    write_atomic(target, body.as_bytes()).unwrap();
                    let got = std::fs::read_to_string(target).unwrap();
                    // Whatever writer won, its file is whole.
                    let first = got.split(' ').take(2).collect::<Vec<_>>().join(" ");
                    assert_eq!(got, format!("{first} ").repeat(2000));
                }
            });
        }
    });
    assert!(leftovers(d.path()).is_empty(), "{:?}", leftovers(d.path()));
}

#[test]
fn a_failed_write_names_the_file_and_leaves_nothing() {
    let d = tempfile::tempdir().unwrap();
    // The destination is a folder: the rename fails.
    let target = d.path().join("000003.txt");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("keep"), "k").unwrap();
    let e = write_atomic(&target, b"x").unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}: cannot write", target.display())), "{e}");
    assert!(leftovers(d.path()).is_empty(), "{:?}", leftovers(d.path()));
    assert_eq!(std::fs::read_to_string(target.join("keep")).unwrap(), "k");
    // A folder that does not exist.
    let missing = d.path().join("no/such/000001.txt");
    let e = write_atomic(&missing, b"x").unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}: cannot write", missing.display())), "{e}");
}
