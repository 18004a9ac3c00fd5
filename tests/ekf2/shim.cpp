// The C ABI of PX4's EKF2 (PX4-ECL) for the Rust wrapper in src/lib.rs: plain structs and
// functions over one `Ekf` object; no C++ type crosses the boundary.
#include <new>
#include <cstdint>
#include <cmath>
#include "EKF/ekf.h"
#include "geo_lookup/geo_mag_declination.h"

extern "C" {

struct geoloc_ekf_params {
	int32_t fusion_mode;
	int32_t vdist_sensor_type;
	float ev_delay_ms;
	float gps_delay_ms;
	float ev_pos_innov_gate;
	float ev_vel_innov_gate;
	float gps_pos_innov_gate;
	float gps_vel_innov_gate;
	float mag_declination_deg;
	int32_t mag_declination_source;
	int32_t gps_check_mask;
	float req_hacc;
	float req_vacc;
	float req_sacc;
	int32_t req_nsats;
	float req_pdop;
	float baro_noise;
};

struct geoloc_ekf_state {
	uint64_t time_us;
	float pos_ned[3];
	float vel_ned[3];
	float quat[4];
	float pos_var[3];
	uint32_t control_status;
	float ev_innov_ratio[4];   // hvel, vvel, hpos, vpos
	float ev_pos_innov[3];     // north, east, down
	float gps_innov_ratio[4];
	float gps_pos_innov[3];
	uint8_t pos_ne_resets;
	uint8_t origin_valid;
	double origin_lat;
	double origin_lon;
	float origin_alt;
};

void *geoloc_ekf_new(void) { return new (std::nothrow) Ekf(); }
void geoloc_ekf_free(void *e) { delete static_cast<Ekf *>(e); }

int geoloc_ekf_init(void *e, uint64_t time_us) { return static_cast<Ekf *>(e)->init(time_us) ? 1 : 0; }

void geoloc_ekf_get_params(void *e, geoloc_ekf_params *p)
{
	const parameters *q = static_cast<Ekf *>(e)->getParamHandle();
	p->fusion_mode = q->fusion_mode;
	p->vdist_sensor_type = q->vdist_sensor_type;
	p->ev_delay_ms = q->ev_delay_ms;
	p->gps_delay_ms = q->gps_delay_ms;
	p->ev_pos_innov_gate = q->ev_pos_innov_gate;
	p->ev_vel_innov_gate = q->ev_vel_innov_gate;
	p->gps_pos_innov_gate = q->gps_pos_innov_gate;
	p->gps_vel_innov_gate = q->gps_vel_innov_gate;
	p->mag_declination_deg = q->mag_declination_deg;
	p->mag_declination_source = q->mag_declination_source;
	p->gps_check_mask = q->gps_check_mask;
	p->req_hacc = q->req_hacc;
	p->req_vacc = q->req_vacc;
	p->req_sacc = q->req_sacc;
	p->req_nsats = q->req_nsats;
	p->req_pdop = q->req_pdop;
	p->baro_noise = q->baro_noise;
}

void geoloc_ekf_set_params(void *e, const geoloc_ekf_params *p)
{
	parameters *q = static_cast<Ekf *>(e)->getParamHandle();
	q->fusion_mode = p->fusion_mode;
	q->vdist_sensor_type = p->vdist_sensor_type;
	q->ev_delay_ms = p->ev_delay_ms;
	q->gps_delay_ms = p->gps_delay_ms;
	q->ev_pos_innov_gate = p->ev_pos_innov_gate;
	q->ev_vel_innov_gate = p->ev_vel_innov_gate;
	q->gps_pos_innov_gate = p->gps_pos_innov_gate;
	q->gps_vel_innov_gate = p->gps_vel_innov_gate;
	q->mag_declination_deg = p->mag_declination_deg;
	q->mag_declination_source = p->mag_declination_source;
	q->gps_check_mask = p->gps_check_mask;
	q->req_hacc = p->req_hacc;
	q->req_vacc = p->req_vacc;
	q->req_sacc = p->req_sacc;
	q->req_nsats = p->req_nsats;
	q->req_pdop = p->req_pdop;
	q->baro_noise = p->baro_noise;
}

void geoloc_ekf_set_in_air(void *e, int in_air) { static_cast<Ekf *>(e)->set_in_air_status(in_air != 0); }

void geoloc_ekf_set_imu(void *e, uint64_t time_us, const float dang[3], const float dvel[3], float dt)
{
	imuSample s{};
	s.time_us = time_us;
	s.delta_ang = Vector3f(dang[0], dang[1], dang[2]);
	s.delta_vel = Vector3f(dvel[0], dvel[1], dvel[2]);
	s.delta_ang_dt = dt;
	s.delta_vel_dt = dt;
	static_cast<Ekf *>(e)->setIMUData(s);
}

void geoloc_ekf_set_baro(void *e, uint64_t time_us, float hgt)
{
	baroSample s{};
	s.time_us = time_us;
	s.hgt = hgt;
	static_cast<Ekf *>(e)->setBaroData(s);
}

void geoloc_ekf_set_mag(void *e, uint64_t time_us, const float mag[3])
{
	magSample s{};
	s.time_us = time_us;
	s.mag = Vector3f(mag[0], mag[1], mag[2]);
	static_cast<Ekf *>(e)->setMagData(s);
}

void geoloc_ekf_set_gps(void *e, uint64_t time_us, int32_t lat, int32_t lon, int32_t alt_mm,
			uint8_t fix_type, float eph, float epv, float sacc, const float vel_ned[3],
			int vel_valid, uint8_t nsats, float pdop)
{
	gps_message g{};
	g.time_usec = time_us;
	g.lat = lat;
	g.lon = lon;
	g.alt = alt_mm;
	g.yaw = NAN;
	g.yaw_offset = 0.0f;
	g.fix_type = fix_type;
	g.eph = eph;
	g.epv = epv;
	g.sacc = sacc;
	g.vel_ned = Vector3f(vel_ned[0], vel_ned[1], vel_ned[2]);
	g.vel_m_s = sqrtf(vel_ned[0] * vel_ned[0] + vel_ned[1] * vel_ned[1]);
	g.vel_ned_valid = vel_valid != 0;
	g.nsats = nsats;
	g.pdop = pdop;
	static_cast<Ekf *>(e)->setGpsData(g);
}

// vel_frame: 0 = body FRD, 1 = local FRD (ECL's velocity_frame_t); NaN fields are not set.
void geoloc_ekf_set_ev(void *e, uint64_t time_us, const float pos[3], const float vel[3],
		       const float quat[4], const float pos_var[3], const float vel_cov[9],
		       float ang_var, int vel_frame)
{
	extVisionSample s{};
	s.time_us = time_us;
	s.pos = Vector3f(pos[0], pos[1], pos[2]);
	s.vel = Vector3f(vel[0], vel[1], vel[2]);
	s.quat = Quatf(quat[0], quat[1], quat[2], quat[3]);
	s.posVar = Vector3f(pos_var[0], pos_var[1], pos_var[2]);
	for (int r = 0; r < 3; r++) {
		for (int c = 0; c < 3; c++) {
			s.velCov(r, c) = vel_cov[3 * r + c];
		}
	}
	s.angVar = ang_var;
	s.vel_frame = vel_frame == 0 ? velocity_frame_t::BODY_FRAME_FRD : velocity_frame_t::LOCAL_FRAME_FRD;
	static_cast<Ekf *>(e)->setExtVisionData(s);
}

int geoloc_ekf_set_origin(void *e, double lat, double lon, float alt)
{
	return static_cast<Ekf *>(e)->setEkfGlobalOrigin(lat, lon, alt) ? 1 : 0;
}

int geoloc_ekf_update(void *e) { return static_cast<Ekf *>(e)->update() ? 1 : 0; }

void geoloc_ekf_state(void *e, geoloc_ekf_state *out)
{
	Ekf *k = static_cast<Ekf *>(e);
	const Vector3f p = k->getPosition();
	const Vector3f v = k->getVelocity();
	const Quatf q = k->getQuaternion();
	const Vector3f pv = k->getPositionVariance();
	for (int i = 0; i < 3; i++) {
		out->pos_ned[i] = p(i);
		out->vel_ned[i] = v(i);
		out->pos_var[i] = pv(i);
	}
	for (int i = 0; i < 4; i++) {
		out->quat[i] = q(i);
	}
	out->time_us = k->get_imu_sample_delayed().time_us;
	out->control_status = k->control_status().value;
	k->getEvVelPosInnovRatio(out->ev_innov_ratio[0], out->ev_innov_ratio[1], out->ev_innov_ratio[2],
				 out->ev_innov_ratio[3]);
	float hv[2], vv, hp[2], vp;
	k->getEvVelPosInnov(hv, vv, hp, vp);
	out->ev_pos_innov[0] = hp[0];
	out->ev_pos_innov[1] = hp[1];
	out->ev_pos_innov[2] = vp;
	k->getGpsVelPosInnovRatio(out->gps_innov_ratio[0], out->gps_innov_ratio[1], out->gps_innov_ratio[2],
				  out->gps_innov_ratio[3]);
	k->getGpsVelPosInnov(hv, vv, hp, vp);
	out->gps_pos_innov[0] = hp[0];
	out->gps_pos_innov[1] = hp[1];
	out->gps_pos_innov[2] = vp;
	float d[2];
	uint8_t n = 0;
	k->get_posNE_reset(d, &n);
	out->pos_ne_resets = n;
	uint64_t t = 0;
	double lat = 0, lon = 0;
	float alt = 0;
	out->origin_valid = k->getEkfGlobalOrigin(t, lat, lon, alt) ? 1 : 0;
	out->origin_lat = lat;
	out->origin_lon = lon;
	out->origin_alt = alt;
}

// The earth's field at a place, from ECL's own tables (geo_lookup): declination, inclination
// (degrees) and strength (gauss).
void geoloc_ekf_mag_field(float lat, float lon, float *decl_deg, float *incl_deg, float *gauss)
{
	*decl_deg = get_mag_declination_degrees(lat, lon);
	*incl_deg = get_mag_inclination_degrees(lat, lon);
	*gauss = get_mag_strength_gauss(lat, lon);
}

}
