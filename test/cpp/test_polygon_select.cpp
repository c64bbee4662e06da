// The constraint cloud's selection core against clouds whose every point is known.
#include <cmath>
#include <cstring>
#include <limits>
#include <stdexcept>

#include <gtest/gtest.h>
#include <sensor_msgs/point_cloud2_iterator.h>

#include "softtrack/polygon_select.h"

namespace
{
/// An organized XYZRGB cloud: the point of pixel (u, v) is (u, v, 100 + u) (mm-like units), and
/// NaN where `hole(u, v)`.
template <class Hole>
sensor_msgs::PointCloud2 makeCloud(int w, int h, Hole hole)
{
  sensor_msgs::PointCloud2 cloud;
  cloud.header.frame_id = "left_frame";
  cloud.width = w;
  cloud.height = h;
  sensor_msgs::PointCloud2Modifier mod(cloud);
  mod.setPointCloud2FieldsByString(2, "xyz", "rgb");
  sensor_msgs::PointCloud2Iterator<float> x(cloud, "x"), y(cloud, "y"), z(cloud, "z");
  const float nan = std::numeric_limits<float>::quiet_NaN();
  for (int v = 0; v < h; ++v)
    for (int u = 0; u < w; ++u, ++x, ++y, ++z)
    {
      const bool empty = hole(u, v);
      *x = empty ? nan : u;
      *y = empty ? nan : v;
      *z = empty ? nan : 100.f + u;
    }
  return cloud;
}

std::vector<cv::Point2f> square(float x0, float y0, float x1, float y1)
{
  return { { x0, y0 }, { x1, y0 }, { x1, y1 }, { x0, y1 } };
}
}  // namespace

TEST(PolygonSelect, SelectsExactlyThePixelsInsideTheSquare)
{
  auto cloud = makeCloud(64, 48, [](int, int) { return false; });
  auto out = softtrack::selectInsidePolygon(cloud, square(10, 5, 29, 24));
  EXPECT_EQ(out.height, 1u);
  EXPECT_EQ(out.width, 20u * 20u);  // pixels 10..29 x 5..24 inclusive
  EXPECT_EQ(out.header.frame_id, "left_frame");
  EXPECT_EQ(out.row_step, out.width * out.point_step);
  sensor_msgs::PointCloud2ConstIterator<float> x(out, "x"), y(out, "y"), z(out, "z");
  for (; x != x.end(); ++x, ++y, ++z)
  {
    EXPECT_GE(*x, 10.f);
    EXPECT_LE(*x, 29.f);
    EXPECT_GE(*y, 5.f);
    EXPECT_LE(*y, 24.f);
    EXPECT_FLOAT_EQ(*z, 100.f + *x);  // each point is the one of its own pixel
  }
}

TEST(PolygonSelect, SkipsPointsWithoutDepth)
{
  auto cloud = makeCloud(64, 48, [](int u, int) { return u < 20; });
  auto out = softtrack::selectInsidePolygon(cloud, square(10, 5, 29, 24));
  EXPECT_EQ(out.width, 10u * 20u);
  EXPECT_TRUE(out.is_dense);
}

TEST(PolygonSelect, TriangleAndOutsideAndDegenerate)
{
  auto cloud = makeCloud(64, 48, [](int, int) { return false; });
  auto tri = softtrack::selectInsidePolygon(cloud, { { 0, 0 }, { 40, 0 }, { 0, 40 } });
  EXPECT_EQ(tri.width, 41u * 42u / 2u);  // pixels with u + v <= 40: the boundary is inside
  EXPECT_EQ(softtrack::selectInsidePolygon(cloud, square(100, 100, 120, 120)).width, 0u);
  EXPECT_EQ(softtrack::selectInsidePolygon(cloud, { { 1, 1 }, { 5, 5 } }).width, 0u);
  // partly outside: clipped to the cloud
  EXPECT_EQ(softtrack::selectInsidePolygon(cloud, square(-10, -10, 9, 9)).width, 100u);
}

TEST(PolygonSelect, ScalesAPolygonFromImageToCloudPixels)
{
  auto p = softtrack::scalePolygon({ { 127.5f, 63.5f } }, 256, 128, 64, 32);
  EXPECT_NEAR(p[0].x, 31.5f, 1e-4);
  EXPECT_NEAR(p[0].y, 15.5f, 1e-4);
}

TEST(PolygonSelect, BoundaryOnTheSurfaceUsesTheNearestPointWithDepth)
{
  auto cloud = makeCloud(64, 48, [](int u, int v) { return u == 10 && v == 5; });
  auto pts = softtrack::polygonOnSurface(cloud, square(10, 5, 29, 24));
  ASSERT_EQ(pts.size(), 4u);
  EXPECT_NEAR(std::hypot(pts[0].x - 10, pts[0].y - 5), 1.0, 1e-6);  // a neighbour of the hole
  EXPECT_FLOAT_EQ(pts[1].x, 29.f);
  EXPECT_FLOAT_EQ(pts[1].z, 129.f);
}

TEST(PolygonSelect, RefusesUnorganizedOrFieldlessClouds)
{
  auto cloud = makeCloud(64, 1, [](int, int) { return false; });
  EXPECT_THROW(softtrack::selectInsidePolygon(cloud, square(1, 0, 5, 0)), std::invalid_argument);
  sensor_msgs::PointCloud2 empty;
  empty.width = 4;
  empty.height = 4;
  EXPECT_THROW(softtrack::selectInsidePolygon(empty, square(0, 0, 2, 2)), std::invalid_argument);
  auto truncated = makeCloud(64, 48, [](int, int) { return false; });
  truncated.data.resize(truncated.data.size() / 2);
  EXPECT_THROW(softtrack::selectInsidePolygon(truncated, square(0, 0, 2, 2)), std::invalid_argument);
}

TEST(PolygonSelect, RefusesFieldsOutsideThePointAndOverflowingSizes)
{
  auto cloud = makeCloud(8, 8, [](int, int) { return false; });
  EXPECT_EQ(softtrack::checkOrganizedCloud(cloud), "");
  auto far_field = cloud;
  far_field.fields[2].offset = 1000;  // z past the 32-byte point: would read past the data
  EXPECT_NE(softtrack::checkOrganizedCloud(far_field).find("outside"), std::string::npos);
  EXPECT_THROW(softtrack::selectInsidePolygon(far_field, square(0, 0, 2, 2)), std::invalid_argument);
  EXPECT_THROW(softtrack::polygonOnSurface(far_field, square(0, 0, 2, 2)), std::invalid_argument);
  // width * point_step wraps to 0 in 32 bits: the check must not pass with a 0 row_step.
  auto wrapped = cloud;
  wrapped.width = 1u << 27;
  wrapped.row_step = 0;
  EXPECT_NE(softtrack::checkOrganizedCloud(wrapped), "");
  auto big_endian = cloud;
  big_endian.is_bigendian = true;
  EXPECT_NE(softtrack::checkOrganizedCloud(big_endian), "");
  auto int_x = cloud;
  int_x.fields[0].datatype = sensor_msgs::PointField::INT32;
  EXPECT_NE(softtrack::checkOrganizedCloud(int_x).find("no float32 field x"), std::string::npos);
}

TEST(PolygonSelect, ConstraintSizeMustBeTheCloudsView)
{
  EXPECT_EQ(softtrack::checkConstraintSize(640, 360, 640, 360), "");
  EXPECT_EQ(softtrack::checkConstraintSize(1280, 720, 640, 360), "");  // same view, scaled
  EXPECT_EQ(softtrack::checkConstraintSize(1281, 721, 640, 360), "");  // odd full size halved
  EXPECT_NE(softtrack::checkConstraintSize(0, 360, 640, 360), "");
  EXPECT_NE(softtrack::checkConstraintSize(640, 0, 640, 360), "");
  EXPECT_NE(softtrack::checkConstraintSize(640, 480, 640, 360), "");  // another aspect
}

TEST(PolygonSelect, ConstraintPolygonNeedsThreeFiniteNearbyVertices)
{
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inf = std::numeric_limits<float>::infinity();
  EXPECT_EQ(softtrack::checkConstraintPolygon(square(10, 10, 20, 20), 64, 48), "");
  EXPECT_EQ(softtrack::checkConstraintPolygon(square(-30, -30, 90, 70), 64, 48), "");  // partly out
  EXPECT_NE(softtrack::checkConstraintPolygon({ { 1, 1 }, { 5, 5 } }, 64, 48).find("2 vertices"),
            std::string::npos);
  EXPECT_NE(softtrack::checkConstraintPolygon({}, 64, 48), "");
  EXPECT_NE(softtrack::checkConstraintPolygon({ { 1, 1 }, { nan, 5 }, { 5, 1 } }, 64, 48).find("not finite"),
            std::string::npos);
  EXPECT_NE(softtrack::checkConstraintPolygon({ { 1, 1 }, { 5, inf }, { 5, 1 } }, 64, 48), "");
  EXPECT_NE(softtrack::checkConstraintPolygon({ { 1, 1 }, { 1e9f, 5 }, { 5, 1 } }, 64, 48).find("far outside"),
            std::string::npos);
}

int main(int argc, char** argv)
{
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
