//! Who is who: the effective user, and names of users and groups for messages.

use std::ffi::{CStr, CString};

/// The effective user id of this process.
pub fn euid() -> u32 {
    // SAFETY: geteuid has no failure mode and no preconditions.
    unsafe { libc::geteuid() }
}

/// `uid 1001 (probeuser)`, or `uid 1001` when the user has no name.
pub fn describe_uid(uid: u32) -> String {
    match user_name(uid) {
        Some(n) => format!("uid {uid} ({n})"),
        None => format!("uid {uid}"),
    }
}

/// The login name of `uid`, if the user database has one.
pub fn user_name(uid: u32) -> Option<String> {
    let mut buf = vec![0u8; 4096];
    // SAFETY: a zeroed passwd is a valid out-parameter; getpwuid_r writes only into `pw`
    // and `buf` (of the length given) and sets `res` to `&pw` or null.
    unsafe {
        let mut pw: libc::passwd = std::mem::zeroed();
        let mut res: *mut libc::passwd = std::ptr::null_mut();
        let rc = libc::getpwuid_r(uid, &mut pw, buf.as_mut_ptr().cast(), buf.len(), &mut res);
        if rc != 0 || res.is_null() || pw.pw_name.is_null() {
            return None;
        }
        Some(CStr::from_ptr(pw.pw_name).to_string_lossy().into_owned())
    }
}

/// The home directory of `uid` from the user database (not `$HOME`, which any caller sets).
pub fn home_of(uid: u32) -> Option<std::path::PathBuf> {
    let mut buf = vec![0u8; 4096];
    // SAFETY: as in `user_name`.
    unsafe {
        let mut pw: libc::passwd = std::mem::zeroed();
        let mut res: *mut libc::passwd = std::ptr::null_mut();
        let rc = libc::getpwuid_r(uid, &mut pw, buf.as_mut_ptr().cast(), buf.len(), &mut res);
        if rc != 0 || res.is_null() || pw.pw_dir.is_null() {
            return None;
        }
        let dir = CStr::from_ptr(pw.pw_dir).to_string_lossy().into_owned();
        Some(std::path::PathBuf::from(dir))
    }
}

/// The id of the group called `name` (or given as a number).
pub fn group_id(name: &str) -> Option<u32> {
    if let Ok(gid) = name.parse::<u32>() {
        return Some(gid);
    }
    let c = CString::new(name).ok()?;
    let mut buf = vec![0u8; 16384];
    // SAFETY: a zeroed group is a valid out-parameter; getgrnam_r writes only into `gr` and
    // `buf` (of the length given) and sets `res` to `&gr` or null.
    unsafe {
        let mut gr: libc::group = std::mem::zeroed();
        let mut res: *mut libc::group = std::ptr::null_mut();
        let rc = libc::getgrnam_r(
            c.as_ptr(),
            &mut gr,
            buf.as_mut_ptr().cast(),
            buf.len(),
            &mut res,
        );
        if rc != 0 || res.is_null() {
            return None;
        }
        Some(gr.gr_gid)
    }
}

/// True when this process may give its files to group `gid`: root, its effective group, or
/// one of its supplementary groups.
pub fn may_use_group(gid: u32) -> bool {
    if euid() == 0 {
        return true;
    }
    // SAFETY: getegid has no failure mode; getgroups writes at most `n` entries.
    unsafe {
        if libc::getegid() == gid {
            return true;
        }
        let n = libc::getgroups(0, std::ptr::null_mut());
        if n <= 0 {
            return false;
        }
        let mut groups = vec![0 as libc::gid_t; n as usize];
        let n = libc::getgroups(n, groups.as_mut_ptr());
        n > 0 && groups[..n as usize].contains(&gid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn root_has_a_name_and_a_home() {
        assert_eq!(user_name(0).as_deref(), Some("root"));
        assert_eq!(describe_uid(0), "uid 0 (root)");
        assert!(home_of(0).is_some());
        assert_eq!(group_id("0"), Some(0));
        assert_eq!(group_id("root"), Some(0));
        assert_eq!(group_id("no-such-group-of-nmpc"), None);
    }
}
