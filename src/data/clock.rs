//! Wall-clock instants as the signal importers read them: integer microseconds since
//! 1970-01-01T00:00 on the source's own clock (UTC for J2735, the controller's local time for
//! ATSPM logs, which carry no zone), so that differences are exact.

/// Microseconds in one second.
pub const US_PER_S: i64 = 1_000_000;

/// Days from 1970-01-01 to the proleptic-Gregorian date `y-m-d` (Howard Hinnant's algorithm).
pub fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m as i64 + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The year of the instant `t_us` (microseconds since 1970-01-01T00:00).
pub fn year_of(t_us: i64) -> i64 {
    let days = t_us.div_euclid(86_400 * US_PER_S);
    // Inverse of `days_from_civil`, year only.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    yoe + era * 400 + i64::from(month <= 2)
}

/// Parses `YYYY-MM-DD[T| ]HH:MM[:SS[.fraction]]` with an optional `Z` or `±HH[:]MM` offset into
/// microseconds since 1970-01-01T00:00. An offset converts the instant to UTC; without one the
/// wall-clock reading is taken as it is. Digits past the sixth of the fraction are truncated.
/// `None` for anything else (including out-of-range fields such as month 13).
pub fn parse_datetime_us(text: &str) -> Option<i64> {
    let s = text.trim();
    let (date, rest) = (s.get(..10)?, s.get(10..)?);
    let mut ymd = date.split('-');
    let (y, m, d) = (ymd.next()?, ymd.next()?, ymd.next()?);
    if y.len() != 4 || m.len() != 2 || d.len() != 2 {
        return None;
    }
    let (y, m, d): (i64, u32, u32) = (digits(y)?, digits(m)?, digits(d)?);
    if !(1..=12).contains(&m) || d == 0 || d > days_in_month(y, m) {
        return None;
    }
    let rest = rest.strip_prefix(['T', 't', ' '])?;
    // Split off the zone: `Z`, or the last `+`/`-` (the date's dashes are already gone).
    let (clock, offset_s) = if let Some(c) = rest.strip_suffix(['Z', 'z']) {
        (c, 0)
    } else if let Some(i) = rest.rfind(['+', '-']) {
        let sign = if rest.as_bytes()[i] == b'-' { -1 } else { 1 };
        let zone = rest[i + 1..].replace(':', "");
        if zone.len() != 4 {
            return None;
        }
        let (hh, mm): (i64, i64) = (digits(&zone[..2])?, digits(&zone[2..])?);
        if hh > 23 || mm > 59 {
            return None;
        }
        (&rest[..i], sign * (hh * 3600 + mm * 60))
    } else {
        (rest, 0)
    };
    let mut hms = clock.split(':');
    let (hh, mm) = (hms.next()?, hms.next()?);
    let sec = hms.next().unwrap_or("00");
    if hms.next().is_some() || hh.len() != 2 || mm.len() != 2 {
        return None;
    }
    let (hh, mm): (i64, i64) = (digits(hh)?, digits(mm)?);
    let (whole, fraction) = sec.split_once('.').unwrap_or((sec, ""));
    if whole.len() != 2 || (sec.contains('.') && fraction.is_empty()) {
        return None;
    }
    let ss: i64 = digits(whole)?;
    if hh > 23 || mm > 59 || ss > 60 {
        return None;
    }
    let mut micros = 0i64;
    for (k, c) in fraction.chars().enumerate() {
        let v = c.to_digit(10)? as i64;
        if k < 6 {
            micros += v * 10i64.pow(5 - k as u32);
        }
    }
    let seconds = days_from_civil(y, m, d) * 86_400 + hh * 3600 + mm * 60 + ss - offset_s;
    Some(seconds * US_PER_S + micros)
}

/// An unsigned decimal field of ASCII digits only (no sign, no spaces).
fn digits<T: std::str::FromStr>(s: &str) -> Option<T> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn days_in_month(y: i64, m: u32) -> u32 {
    match m {
        4 | 6 | 9 | 11 => 30,
        2 if (y % 4 == 0 && y % 100 != 0) || y % 400 == 0 => 29,
        2 => 28,
        _ => 31,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instants_parse_with_and_without_zone() {
        // 2022-10-18T23:02:53.824251Z = 1666134173 s (`date -u -d ... +%s`).
        assert_eq!(parse_datetime_us("2022-10-18T23:02:53.824251Z"), Some(1_666_134_173_824_251));
        assert_eq!(parse_datetime_us("2024-04-15 12:00:00"), Some(1_713_182_400 * US_PER_S));
        assert_eq!(parse_datetime_us("2024-04-15 12:00:00.1"), Some(1_713_182_400 * US_PER_S + 100_000));
        assert_eq!(parse_datetime_us("2024-04-15T14:00:00+02:00"), Some(1_713_182_400 * US_PER_S));
        assert_eq!(parse_datetime_us("2024-04-15T07:00-0500"), Some(1_713_182_400 * US_PER_S));
        assert_eq!(parse_datetime_us("2024-02-29 00:00:00"), Some(days_from_civil(2024, 2, 29) * 86_400 * US_PER_S));
        for bad in
            ["2023-02-29 00:00:00", "2024-13-01 00:00", "2024-04-15", "15/04/2024 12:00", "2024-04-15 1:00", "2024-04-15 12:00:00.", ""]
        {
            assert_eq!(parse_datetime_us(bad), None, "{bad}");
        }
    }

    #[test]
    fn years_invert_the_civil_days() {
        for y in [1969, 1970, 2000, 2022, 2024, 2100] {
            let start = days_from_civil(y, 1, 1) * 86_400 * US_PER_S;
            assert_eq!(year_of(start), y);
            assert_eq!(year_of(start - 1), y - 1);
        }
    }
}
