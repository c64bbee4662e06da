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

int main(int argc, char** argv)
{
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
