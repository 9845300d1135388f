//! A second local user, made by the test that needs one (useradd needs root, as `.ci/run`
//! has: without it the test fails and says so).

use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::Command;

/// A user made for one test, removed when dropped.
pub struct User {
    /// The login name.
    pub name: String,
    /// Its uid.
    pub uid: u32,
    /// Its primary gid.
    pub gid: u32,
}

impl User {
    /// Makes a system user named after `tag` and this test process (useradd; needs root).
    pub fn create(tag: &str) -> Self {
        // SAFETY: geteuid has no failure mode.
        let euid = unsafe { libc::geteuid() };
        assert_eq!(
            euid, 0,
            "this test makes a second local user with useradd, which needs root (the CI runs as root); it is running as uid {euid}"
        );
        let name = format!("nmpct{tag}{}", std::process::id() % 1_000_000);
        let out = Command::new("useradd")
            .args(["--system", "--no-create-home", "--user-group"])
            .args(["--shell", "/usr/sbin/nologin", &name])
            .output()
            .unwrap_or_else(|e| {
                panic!("cannot run useradd ({e}): install the passwd package, the test needs a second user")
            });
        assert!(
            out.status.success(),
            "useradd {name} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        let id = |flag: &str| -> u32 {
            let o = Command::new("id").args([flag, &name]).output().expect("id");
            String::from_utf8_lossy(&o.stdout)
                .trim()
                .parse()
                .unwrap_or_else(|_| panic!("id {flag} {name}: {o:?}"))
        };
        let (uid, gid) = (id("-u"), id("-g"));
        assert_ne!(uid, 0);
        Self { name, uid, gid }
    }

    /// Runs `sh -c script` as this user, with `args` as `$1...`; returns its stdout.
    pub fn sh(&self, script: &str, args: &[PathBuf]) -> String {
        let out = Command::new("sh")
            .arg("-c")
            .arg(script)
            .arg("sh")
            .args(args)
            .uid(self.uid)
            .gid(self.gid)
            .current_dir("/")
            .output()
            .expect("running sh as the second user");
        String::from_utf8_lossy(&out.stdout).into_owned()
    }
}

impl Drop for User {
    fn drop(&mut self) {
        match Command::new("userdel").arg(&self.name).output() {
            Ok(o) if o.status.success() => {}
            other => eprintln!("userdel {} failed: {other:?}", self.name),
        }
    }
}
